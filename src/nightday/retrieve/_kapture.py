"""kapture's text files (NAVER LABS Europe's pivot format, v1.1), without the kapture package.

What a retrieval step reads from a kapture dataset and hands to kapture-localization:

- ``sensors/records_camera.txt``: ``timestamp, device_id, image_path`` (the image path is
  relative to ``sensors/records_data/``; nightday names images by it);
- ``sensors/trajectories.txt``: ``timestamp, device_id, qw, qx, qy, qz, tx, ty, tz``, world to
  device, the convention of :class:`~nightday.retrieve.Pose`; ``device_id`` is a camera or a rig;
- ``sensors/rigs.txt``: ``rig_device_id, sensor_device_id, qw, qx, qy, qz, tx, ty, tz``, rig to
  sensor: a camera of a rig whose pose is known has ``T_cam_world = T_cam_rig T_rig_world``;
- a pairsfile: ``query_image, mapping_image, score``, higher is better (kapture-localization's
  ``--pairsfile-path``);
- ``reconstruction/global_features/<type>/``: ``global_features.txt`` (``name, dtype, dsize,
  metric_type``) and one raw little-endian ``<image_path>.gfeat`` per image.

Every file is UTF-8, comma separated, its first line ``# kapture format: 1.1``; other ``#`` lines
and blank lines are comments. Reference: M. Humenberger et al., "Robust Image Retrieval-based
Visual Localization using Kapture", arXiv 2007.13867 (the format's description is
``kapture_format.adoc`` of github.com/naver/kapture).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from nightday.errors import PoseFileError
from nightday.io import atomic_write
from nightday.retrieve._formats import _floats, _lines, _pose
from nightday.retrieve._pose import Pose

__all__ = [
    "read_kapture_records",
    "write_kapture_records",
    "read_kapture_poses",
    "write_kapture_trajectories",
    "read_kapture_pairs",
    "write_kapture_pairs",
    "read_kapture_global_features",
    "write_kapture_global_features",
]

_HEADER = "# kapture format: 1.1"  # the first line of every kapture text file

_Record = tuple[int, str]  # (timestamp, device_id)


def is_kapture(root: str | os.PathLike[str]) -> bool:
    """Whether ``root`` is a kapture dataset folder (it has ``sensors/records_camera.txt``)."""
    return (Path(root) / "sensors" / "records_camera.txt").is_file()


def _sensors_file(root: str | os.PathLike[str], name: str) -> Path:
    path = Path(root) / "sensors" / name
    if not path.is_file():
        raise PoseFileError(f"{path}: no such file ({Path(root)} is not a kapture dataset with {name})")
    return path


def _timestamp(path: Path, number: int, token: str) -> int:
    try:
        return int(token)
    except ValueError:
        raise PoseFileError(f"{path}:{number}: timestamp {token!r} is not an integer") from None


def _transforms(path: Path, fields: int, what: str) -> dict[tuple[object, str], Pose]:
    """``(key, device) -> Pose`` of a trajectories or rigs file (key: timestamp or rig id)."""
    out: dict[tuple[object, str], Pose] = {}
    for number, tokens in _lines(path, sep=","):
        if len(tokens) != fields:
            raise PoseFileError(f"{path}:{number}: expected '{what}', got {len(tokens)} fields")
        key: object = _timestamp(path, number, tokens[0]) if what.startswith("timestamp") else tokens[0]
        values = _floats(path, number, tokens[2:], "pose")
        out[(key, tokens[1])] = _pose(path, number, Pose, tuple(values[:4]), tuple(values[4:]))
    return out


def read_kapture_records(root: str | os.PathLike[str]) -> dict[str, _Record]:
    """``image_path -> (timestamp, device_id)`` of ``root/sensors/records_camera.txt``.

    Raises:
        PoseFileError: no such file, a malformed line or an image recorded twice (names the line).

    Example:
        >>> import tempfile, pathlib
        >>> root = pathlib.Path(tempfile.mkdtemp())
        >>> (root / "sensors").mkdir()
        >>> _ = (root / "sensors" / "records_camera.txt").write_text(
        ...     "# kapture format: 1.1\\n# timestamp, device_id, image_path\\n7, cam0, query/q7.jpg\\n")
        >>> read_kapture_records(root)
        {'query/q7.jpg': (7, 'cam0')}
    """
    path = _sensors_file(root, "records_camera.txt")
    records: dict[str, _Record] = {}
    for number, tokens in _lines(path, sep=","):
        if len(tokens) != 3:
            raise PoseFileError(f"{path}:{number}: expected 'timestamp, device_id, image_path', "
                                f"got {len(tokens)} fields")
        if tokens[2] in records:
            raise PoseFileError(f"{path}:{number}: {tokens[2]!r} is recorded twice")
        records[tokens[2]] = (_timestamp(path, number, tokens[0]), tokens[1])
    return records


def write_kapture_records(path: str | os.PathLike[str], records: Mapping[str, _Record]) -> Path:
    """Write ``image_path -> (timestamp, device_id)`` as a kapture ``records_camera.txt`` (atomically),
    ordered by timestamp and device.

    Raises:
        PoseFileError: an image path or device id contains a comma.

    Example:
        >>> import tempfile, pathlib
        >>> root = pathlib.Path(tempfile.mkdtemp())
        >>> _ = write_kapture_records(root / "sensors" / "records_camera.txt", {"query/q7.jpg": (7, "cam0")})
        >>> read_kapture_records(root)
        {'query/q7.jpg': (7, 'cam0')}
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = sorted((int(t), _check_field(d, "device id"), _check_field(n, "image path")) for n, (t, d) in records.items())
    with atomic_write(path, "w") as handle:
        handle.write(f"{_HEADER}\n# timestamp, device_id, image_path\n")
        handle.writelines(f"{t}, {d}, {n}\n" for t, d, n in rows)
    return path


def read_kapture_poses(root: str | os.PathLike[str]) -> dict[str, Pose]:
    """World-to-camera poses of a kapture dataset's images, by image path.

    Each image of ``records_camera.txt`` takes its ``(timestamp, device_id)`` pose from
    ``trajectories.txt``; a camera of a rig (``rigs.txt``, nested rigs too) whose own pose is
    not given takes the rig's pose at that timestamp composed with its rig-to-camera pose.
    Images without a pose are left out.

    Raises:
        PoseFileError: a missing ``records_camera.txt`` or ``trajectories.txt``, or a malformed line.

    Example:
        >>> import tempfile, pathlib
        >>> root = pathlib.Path(tempfile.mkdtemp())
        >>> (root / "sensors").mkdir()
        >>> _ = (root / "sensors" / "records_camera.txt").write_text("0, cam0, map/a.jpg\\n1, cam0, map/b.jpg\\n")
        >>> _ = (root / "sensors" / "trajectories.txt").write_text("0, cam0, 1, 0, 0, 0, 2.5, 0, 0\\n")
        >>> {name: pose.tvec for name, pose in read_kapture_poses(root).items()}
        {'map/a.jpg': (2.5, 0.0, 0.0)}
    """
    records = read_kapture_records(root)
    trajectories = _transforms(_sensors_file(root, "trajectories.txt"), 9,
                               "timestamp, device_id, qw, qx, qy, qz, tx, ty, tz")
    rigs_path = Path(root) / "sensors" / "rigs.txt"
    in_rig: dict[str, tuple[str, Pose]] = {}  # sensor -> (its rig, rig-to-sensor pose)
    if rigs_path.is_file():
        for (rig, sensor), pose in _transforms(rigs_path, 9, "rig_device_id, sensor_device_id, qw, qx, qy, qz, "
                                                            "tx, ty, tz").items():
            in_rig[sensor] = (str(rig), pose)

    def world_to(timestamp: int, device: str, depth: int = 0) -> Pose | None:
        if (timestamp, device) in trajectories:
            return trajectories[(timestamp, device)]
        if device not in in_rig or depth > 10:
            return None
        rig, device_from_rig = in_rig[device]
        rig_from_world = world_to(timestamp, rig, depth + 1)
        if rig_from_world is None:
            return None
        return Pose.from_matrix(device_from_rig.to_matrix() @ rig_from_world.to_matrix())

    poses: dict[str, Pose] = {}
    for image, (timestamp, device) in records.items():
        if (found := world_to(timestamp, device)) is not None:
            poses[image] = found
    return poses


def _check_field(value: str, what: str) -> str:
    if "," in value or "\n" in value:
        raise PoseFileError(f"kapture fields are comma separated: the {what} {value!r} must not contain a comma")
    return value


def write_kapture_trajectories(path: str | os.PathLike[str], poses: Mapping[str, Pose],
                               records: Mapping[str, _Record]) -> Path:
    """Write estimated poses as a kapture ``trajectories.txt`` (atomically), ordered by timestamp
    and device, each image under its ``(timestamp, device_id)`` from ``records`` (the query
    dataset's, :func:`read_kapture_records`).

    Raises:
        PoseFileError: an image with a pose is not in ``records``.

    Example:
        >>> import tempfile, pathlib
        >>> out = pathlib.Path(tempfile.mkdtemp()) / "trajectories.txt"
        >>> _ = write_kapture_trajectories(out, {"q/1.jpg": Pose((1, 0, 0, 0), (0, 0, 2))}, {"q/1.jpg": (1, "cam0")})
        >>> out.read_text().splitlines()[-1]
        '1, cam0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0'
    """
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    rows = []
    for image, pose in poses.items():
        if image not in records:
            raise PoseFileError(f"{image!r} has a pose but no camera record (timestamp, device): give the records of "
                                "the dataset its queries came from (read_kapture_records)")
        timestamp, device = records[image]
        rows.append((timestamp, _check_field(device, "device id"), pose))
    with atomic_write(path, "w") as handle:
        handle.write(f"{_HEADER}\n# timestamp, device_id, qw, qx, qy, qz, tx, ty, tz\n")
        for timestamp, device, pose in sorted(rows, key=lambda row: (row[0], row[1])):
            values = ", ".join(repr(float(v)) for v in (*pose.qvec, *pose.tvec))
            handle.write(f"{timestamp}, {device}, {values}\n")
    return Path(path)


def read_kapture_pairs(path: str | os.PathLike[str]) -> list[tuple[str, str, float]]:
    """Read a kapture pairsfile: ``(query_image, mapping_image, score)``.

    Raises:
        PoseFileError: a line without three fields or with a score that is not a number.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "pairs.txt"
        >>> _ = p.write_text("# kapture format: 1.1\\nquery/q.jpg, map/a.jpg, 0.75\\n")
        >>> read_kapture_pairs(p)
        [('query/q.jpg', 'map/a.jpg', 0.75)]
    """
    pairs = []
    for number, tokens in _lines(path, sep=","):
        if len(tokens) != 3:
            raise PoseFileError(f"{path}:{number}: expected 'query_image, mapping_image, score', "
                                f"got {len(tokens)} fields")
        pairs.append((tokens[0], tokens[1], _floats(path, number, tokens[2:], "score")[0]))
    return pairs


def write_kapture_pairs(path: str | os.PathLike[str], pairs: Iterable[tuple[str, str, float]]) -> Path:
    """Write a kapture pairsfile (atomically): ``query_image, mapping_image, score`` lines.

    For :class:`~nightday.retrieve.LocalizationResult` lists, the score of unit descriptors
    is their cosine similarity, ``1 - d / 2`` of the squared L2 distance ``d``.

    Raises:
        PoseFileError: an image name contains a comma.

    Example:
        >>> import tempfile, pathlib
        >>> p = write_kapture_pairs(pathlib.Path(tempfile.mkdtemp()) / "pairs.txt", [("q.jpg", "a.jpg", 0.9)])
        >>> read_kapture_pairs(p)
        [('q.jpg', 'a.jpg', 0.9)]
    """
    with atomic_write(path, "w") as handle:
        handle.write(f"{_HEADER}\n# query_image, map_image, score\n")
        for query, reference, score in pairs:
            _check_field(query, "image name")
            _check_field(reference, "image name")
            handle.write(f"{query}, {reference}, {float(score)!r}\n")
    return Path(path)


def _global_features_folder(root: str | os.PathLike[str], feature_type: str) -> Path:
    if not feature_type or "/" in feature_type or "\\" in feature_type:
        raise PoseFileError(f"global feature type {feature_type!r} must be a plain folder name, e.g. 'densevlad'")
    return Path(root) / "reconstruction" / "global_features" / feature_type


def write_kapture_global_features(root: str | os.PathLike[str], names: Sequence[str], vectors: np.ndarray,
                                  feature_type: str = "densevlad", metric: str = "L2") -> Path:
    """Write one vector per image as kapture global features of ``root`` (float32, little-endian),
    for kapture-localization's pairing (``kapture_compute_image_pairs.py``).

    Args:
        root: the kapture dataset folder.
        names: the images' paths relative to ``sensors/records_data/``.
        vectors: ``(N, D)`` descriptors, in the order of ``names``; rows that are not finite
            (failed encodings) are skipped.
        feature_type: the folder under ``reconstruction/global_features/``.
        metric: the metric written to ``global_features.txt`` (for information).

    Returns:
        The feature type's folder.

    Example:
        >>> import tempfile
        >>> folder = write_kapture_global_features(tempfile.mkdtemp(), ["map/a.jpg"], np.ones((1, 4)))
        >>> sorted(p.name for p in folder.rglob("*") if p.is_file())
        ['a.jpg.gfeat', 'global_features.txt']
    """
    vectors = np.asarray(vectors, dtype="<f4")
    if vectors.ndim != 2 or len(vectors) != len(names):
        raise PoseFileError(f"{len(names)} image names but vectors of shape {vectors.shape} (expected (N, D))")
    folder = _global_features_folder(root, feature_type)
    folder.mkdir(parents=True, exist_ok=True)
    info = (f"{_HEADER}\n# name, dtype, dsize, metric_type\n"
            f"{_check_field(feature_type, 'feature type')}, float32, {vectors.shape[1]}, "
            f"{_check_field(metric, 'metric')}\n")
    path = folder / "global_features.txt"
    # written in chunks (``nightday vlad --out``): the same header is not rewritten each time
    if not path.is_file() or path.read_text(encoding="utf-8") != info:
        with atomic_write(path, "w") as handle:
            handle.write(info)
    for name, vector in zip(names, vectors):
        if not np.isfinite(vector).all():
            continue
        target = folder / f"{name}.gfeat"
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(target) as out:
            out.write(vector.tobytes())
    return folder


def read_kapture_global_features(root: str | os.PathLike[str], names: Sequence[str],
                                 feature_type: str = "densevlad") -> np.ndarray:
    """The global features of ``names`` written by :func:`write_kapture_global_features` (or by
    kapture itself), ``(N, D)`` float32.

    Raises:
        PoseFileError: no ``global_features.txt``, an unsupported dtype, or an image whose
            ``.gfeat`` file is missing or of the wrong size.

    Example:
        >>> import tempfile
        >>> root = tempfile.mkdtemp()
        >>> _ = write_kapture_global_features(root, ["map/a.jpg"], np.arange(4.0)[None])
        >>> read_kapture_global_features(root, ["map/a.jpg"]).tolist()
        [[0.0, 1.0, 2.0, 3.0]]
    """
    folder = _global_features_folder(root, feature_type)
    info = folder / "global_features.txt"
    rows = list(_lines(info, sep=","))
    if len(rows) != 1 or len(rows[0][1]) != 4:
        raise PoseFileError(f"{info}: expected one line 'name, dtype, dsize, metric_type'")
    number, (_, dtype, dsize, _) = rows[0]
    try:
        kind = np.dtype(dtype).newbyteorder("<")
        size = int(dsize)
    except (TypeError, ValueError):
        raise PoseFileError(f"{info}:{number}: dtype {dtype!r} / dsize {dsize!r} not understood") from None
    out = np.empty((len(names), size), np.float32)
    for row, name in enumerate(names):
        path = folder / f"{name}.gfeat"
        if not path.is_file():
            raise PoseFileError(f"{path}: no global feature for {name!r}")
        data = np.frombuffer(path.read_bytes(), dtype=kind)
        if data.size != size:
            raise PoseFileError(f"{path}: {data.size} values, {info} says {size}")
        out[row] = data
    return out
