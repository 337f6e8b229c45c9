"""Files of the localization field: hloc pairs and poses, NVM, RobotCar Seasons, submissions
(kapture's are in :mod:`nightday.retrieve._kapture`).

Formats (all plain text, one record per line, ``#`` comments and blank lines ignored):

- hloc retrieval pairs: ``query_name reference_name``.
- hloc / visuallocalization.net poses: ``name qw qx qy qz tx ty tz``, world-to-camera.
- NVM v3 (VisualSFM; the RobotCar Seasons reference reconstruction): ``NVM_V3``, then
  the camera count, then per camera ``name f qw qx qy qz cx cy cz r 0`` with the
  world-to-camera quaternion and the camera *centre*.
- RobotCar Seasons v2 training ground truth (``robotcar_v2_train.txt``): the image name
  followed by the 16 (or 12) entries of the row-major camera-to-world matrix.
- Query lists (``*_queries_with_intrinsics.txt``): the first token of each line is the name.

References: T. Sattler et al., "Benchmarking 6DOF Outdoor Visual Localization in Changing
Conditions", CVPR 2018 (RobotCar Seasons, the evaluation server at visuallocalization.net);
P.-E. Sarlin et al., "From Coarse to Fine", CVPR 2019 (hloc file conventions);
C. Wu, VisualSFM (the NVM format).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path

import numpy as np

from nightday.errors import NightdayError, PoseFileError
from nightday.io import atomic_write
from nightday.retrieve._pose import Pose

__all__ = [
    "read_pairs",
    "write_pairs",
    "read_poses",
    "write_poses",
    "read_nvm",
    "read_robotcar_v2_train",
    "read_query_list",
    "write_submission",
    "read_pose_file",
]


def _lines(path: str | os.PathLike[str], sep: str | None = None) -> Iterator[tuple[int, list[str]]]:
    """``(line number, fields)`` of each data line: split on white space, or on ``sep`` with
    the spaces around each field dropped (kapture's comma-separated files)."""
    path = Path(path)
    if not path.is_file():
        raise PoseFileError(f"{path}: no such file")
    # utf-8-sig: a byte-order mark (Windows editors write one) is not part of the first name.
    with open(path, encoding="utf-8-sig") as handle:
        number = 0
        try:
            for number, line in enumerate(handle, start=1):
                stripped = line.strip()
                if stripped and not stripped.startswith("#"):
                    yield number, stripped.split() if sep is None else [t.strip() for t in stripped.split(sep)]
        except UnicodeDecodeError as exc:
            raise PoseFileError(f"{path}:{number + 1}: not UTF-8 text ({exc.reason} at byte {exc.start} of the "
                                "read block); re-save the file as UTF-8") from exc


def _floats(path: str | os.PathLike[str], number: int, tokens: list[str], what: str) -> list[float]:
    try:
        return [float(t) for t in tokens]
    except ValueError as exc:
        raise PoseFileError(f"{path}:{number}: {what}: cannot parse numbers ({exc})") from exc


def _pose(path: str | os.PathLike[str], number: int, make: Callable[..., Pose], *args: object) -> Pose:
    try:
        return make(*args)
    except NightdayError as exc:
        raise PoseFileError(f"{path}:{number}: {exc}") from exc


def read_pairs(path: str | os.PathLike[str]) -> list[tuple[str, str]]:
    """Read hloc retrieval pairs.

    Raises:
        PoseFileError: a line without exactly two names (names the line).

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "pairs.txt"
        >>> _ = p.write_text("# retrieval\\nq.jpg db.jpg\\n")
        >>> read_pairs(p)
        [('q.jpg', 'db.jpg')]
    """
    pairs = []
    for number, tokens in _lines(path):
        if len(tokens) != 2:
            raise PoseFileError(f"{path}:{number}: expected 'query_name reference_name', got {len(tokens)} fields")
        pairs.append((tokens[0], tokens[1]))
    return pairs


def write_pairs(path: str | os.PathLike[str], pairs: Iterable[tuple[str, str]]) -> Path:
    """Write hloc retrieval pairs (atomically).

    Example:
        >>> import tempfile, pathlib
        >>> p = write_pairs(pathlib.Path(tempfile.mkdtemp()) / "pairs.txt", [("q.jpg", "db.jpg")])
        >>> read_pairs(p)
        [('q.jpg', 'db.jpg')]
    """
    with atomic_write(path, "w") as handle:
        for query, ref in pairs:
            if any(c.isspace() for c in query + ref):
                raise PoseFileError(f"image names must not contain spaces: {query!r}, {ref!r}")
            handle.write(f"{query} {ref}\n")
    return Path(path)


def read_poses(path: str | os.PathLike[str]) -> dict[str, Pose]:
    """Read ``name qw qx qy qz tx ty tz`` lines (world-to-camera).

    Raises:
        PoseFileError: a malformed line or a duplicate name (names the line).

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "poses.txt"
        >>> _ = p.write_text("a.jpg 1 0 0 0 0.5 0 0\\n")
        >>> read_poses(p)["a.jpg"].tvec
        (0.5, 0.0, 0.0)
    """
    poses: dict[str, Pose] = {}
    for number, tokens in _lines(path):
        if len(tokens) != 8:
            raise PoseFileError(f"{path}:{number}: expected 'name qw qx qy qz tx ty tz', got {len(tokens)} fields")
        values = _floats(path, number, tokens[1:], "pose")
        if tokens[0] in poses:
            raise PoseFileError(f"{path}:{number}: duplicate pose for {tokens[0]!r}")
        poses[tokens[0]] = _pose(path, number, Pose, tuple(values[:4]), tuple(values[4:]))
    return poses


def write_poses(path: str | os.PathLike[str], poses: Mapping[str, Pose]) -> Path:
    """Write ``name qw qx qy qz tx ty tz`` lines (atomically, full float precision).

    Example:
        >>> import tempfile, pathlib
        >>> p = write_poses(pathlib.Path(tempfile.mkdtemp()) / "poses.txt", {"a.jpg": Pose((1, 0, 0, 0), (1, 2, 3))})
        >>> read_poses(p)["a.jpg"].tvec
        (1.0, 2.0, 3.0)
    """
    with atomic_write(path, "w") as handle:
        for name, pose in poses.items():
            values = " ".join(repr(float(v)) for v in (*pose.qvec, *pose.tvec))
            handle.write(f"{name} {values}\n")
    return Path(path)


def read_nvm(path: str | os.PathLike[str], image_suffix: str | None = None) -> dict[str, Pose]:
    """Camera poses of an NVM v3 reconstruction.

    Args:
        path: the ``.nvm`` file.
        image_suffix: replace each name's extension (RobotCar Seasons' NVM says
            ``.png`` while the released images are ``.jpg``: pass ``".jpg"``).

    Raises:
        PoseFileError: bad header, count, or camera line (names the line).

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "model.nvm"
        >>> _ = p.write_text("NVM_V3\\n\\n1\\nrear/1.png 400 1 0 0 0 2 0 0 0 0\\n")
        >>> read_nvm(p, image_suffix=".jpg")["rear/1.jpg"].center.tolist()
        [2.0, 0.0, 0.0]
    """
    rows = iter(_lines(path))
    try:
        number, header = next(rows)
    except StopIteration:
        raise PoseFileError(f"{path}: empty NVM file") from None
    if header[0] != "NVM_V3":
        raise PoseFileError(f"{path}:{number}: expected the NVM_V3 header, got {header[0]!r}")
    try:
        number, count_tokens = next(rows)
        count = int(count_tokens[0])
    except (StopIteration, ValueError):
        raise PoseFileError(f"{path}: missing or bad camera count after the header") from None
    poses: dict[str, Pose] = {}
    for _ in range(count):
        try:
            number, tokens = next(rows)
        except StopIteration:
            raise PoseFileError(f"{path}: file ends after {len(poses)} of {count} cameras") from None
        if len(tokens) < 10:
            raise PoseFileError(f"{path}:{number}: expected 'name f qw qx qy qz cx cy cz r 0', got {len(tokens)} fields")
        values = _floats(path, number, tokens[1:10], "NVM camera")
        name = tokens[0]
        if image_suffix is not None:
            name = str(Path(name).with_suffix(image_suffix))
        poses[name] = _pose(path, number, Pose.from_center, values[1:5], values[5:8])
    return poses


def read_robotcar_v2_train(path: str | os.PathLike[str]) -> dict[str, Pose]:
    """RobotCar Seasons v2 training poses: name + row-major 4x4 (or 3x4) camera-to-world matrix.

    Raises:
        PoseFileError: a line with another field count or a non-rigid matrix.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "robotcar_v2_train.txt"
        >>> _ = p.write_text("night/rear/1.jpg 1 0 0 3 0 1 0 0 0 0 1 0 0 0 0 1\\n")
        >>> read_robotcar_v2_train(p)["night/rear/1.jpg"].center.tolist()
        [3.0, 0.0, 0.0]
    """
    poses: dict[str, Pose] = {}
    for number, tokens in _lines(path):
        if len(tokens) not in (13, 17):
            raise PoseFileError(f"{path}:{number}: expected a name and 12 or 16 matrix entries, got {len(tokens) - 1}")
        values = np.array(_floats(path, number, tokens[1:], "matrix")).reshape(-1, 4)
        rot = values[:3, :3]
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4):
            raise PoseFileError(f"{path}:{number}: the 3x3 block is not a rotation (R R^T != I)")
        poses[tokens[0]] = _pose(path, number, Pose.from_cam_to_world, values[:3])
    return poses


def read_pose_file(path: str | os.PathLike[str], nvm_suffix: str | None = None) -> dict[str, Pose]:
    """Poses from any supported file, told apart by content: hloc poses, NVM, RobotCar v2 training,
    or a kapture dataset folder.

    ``.nvm`` files are read with :func:`read_nvm`; other files whose first data line has 13
    or 17 fields with :func:`read_robotcar_v2_train`; the rest with :func:`read_poses`. A
    folder with ``sensors/records_camera.txt`` is read with
    :func:`~nightday.retrieve.read_kapture_poses` (names: image paths relative to
    ``sensors/records_data/``).

    Raises:
        PoseFileError: missing file, another directory, or a file that does not parse.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "poses.txt"
        >>> _ = p.write_text("a.jpg 1 0 0 0 0 0 0\\n")
        >>> list(read_pose_file(p))
        ['a.jpg']
    """
    from nightday.retrieve._kapture import is_kapture, read_kapture_poses

    path = Path(path)
    if path.is_dir() and is_kapture(path):
        return read_kapture_poses(path)
    if not path.is_file():
        what = ("is a directory, not a pose file nor a kapture dataset (no sensors/records_camera.txt)"
                if path.is_dir() else "no such file")
        raise PoseFileError(f"{path}: {what}")
    if path.suffix.lower() == ".nvm":
        return read_nvm(path, image_suffix=nvm_suffix)
    first = next((tokens for _, tokens in _lines(path)), [])
    if len(first) in (13, 17):
        return read_robotcar_v2_train(path)
    return read_poses(path)


def read_query_list(path: str | os.PathLike[str]) -> list[str]:
    """Names from a query list (the first token of each line; intrinsics are ignored).

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "night_queries_with_intrinsics.txt"
        >>> _ = p.write_text("night/rear/1.jpg SIMPLE_RADIAL 1024 1024 400 512 512 0\\n")
        >>> read_query_list(p)
        ['night/rear/1.jpg']
    """
    return [tokens[0] for _, tokens in _lines(path)]


def write_submission(path: str | os.PathLike[str], poses: Mapping[str, Pose], camera: str = "rear") -> Path:
    """Write a visuallocalization.net RobotCar Seasons submission: ``rear/<timestamp>.jpg qw qx qy qz tx ty tz``.

    Only images of ``camera`` are written (the benchmark evaluates the rear camera);
    names like ``night/rear/123.jpg`` are reduced to ``rear/123.jpg``.

    Raises:
        PoseFileError: no pose of that camera.

    Example:
        >>> import tempfile, pathlib
        >>> poses = {"night/rear/1.jpg": Pose((1, 0, 0, 0), (0, 0, 0)), "night/left/1.jpg": Pose((1, 0, 0, 0), (0, 0, 0))}
        >>> p = write_submission(pathlib.Path(tempfile.mkdtemp()) / "sub.txt", poses)
        >>> p.read_text().split()[0]
        'rear/1.jpg'
    """
    selected: dict[str, Pose] = {}
    for name, pose in poses.items():
        parts = Path(name).parts
        if camera in parts:
            short = "/".join(parts[parts.index(camera):])
            selected[short] = pose
    if not selected:
        raise PoseFileError(f"no pose of the {camera!r} camera among {len(poses)} poses")
    return write_poses(path, selected)
