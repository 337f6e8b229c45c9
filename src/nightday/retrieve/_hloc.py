"""hloc global-feature files: write nightday descriptors for hloc, read hloc's (NetVLAD, OpenIBL...) for nightday.

The layout is the one ``hloc.extract_features`` writes and ``hloc.pairs_from_retrieval`` reads:
an HDF5 file with one group per image name (names with ``/`` become nested groups), each
holding a ``global_descriptor`` dataset (1-D, float16 with hloc's default ``as_half``,
float32 otherwise) and an ``image_size`` dataset (``[width, height]``). hloc ranks database
images by the dot product of these vectors, so they should be L2-normalised (nightday's
PCA-whitened DenseVLADs are).

Needs the optional ``h5py`` (``pip install "nightday[hloc]"``).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nightday.errors import ConfigError, DatasetError, OutputError, ShapeError
from nightday.io import ImageLike, image_sequence

__all__ = ["write_hloc_global_features", "read_hloc_global_features", "HlocGlobalFeatures", "HLOC_KEY"]

logger = logging.getLogger(__name__)

#: The dataset name hloc's retrieval step reads.
HLOC_KEY = "global_descriptor"


def _h5py() -> Any:
    try:
        import h5py
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ConfigError("hloc feature files need h5py: pip install \"nightday[hloc]\"") from exc
    return h5py


def write_hloc_global_features(path: str | os.PathLike[str], names: Sequence[str], vectors: np.ndarray, *,
                               as_half: bool = True, image_sizes: Sequence[tuple[int, int]] | None = None,
                               key: str = HLOC_KEY) -> Path:
    """Write (or update) an hloc global-feature file: one group per name with ``key`` inside.

    Groups already in the file under the same names are replaced (as hloc does), the
    others kept, so query and database descriptors can share one file.

    Args:
        path: the ``.h5`` file.
        names: image names, as hloc knows them (relative paths such as ``night/001.jpg``).
        vectors: ``(N, D)`` descriptors.
        as_half: store float16 (hloc's default) instead of float32.
        image_sizes: per image ``(width, height)``, stored as hloc's ``image_size``.
        key: the dataset name (``global_descriptor`` for hloc's retrieval).

    Raises:
        ShapeError: vectors not ``(len(names), D)``. DatasetError: duplicate names.
        OutputError: the file cannot be written.

    Example:
        >>> import tempfile, numpy as np
        >>> path = Path(tempfile.mkdtemp()) / "feats.h5"
        >>> _ = write_hloc_global_features(path, ["db/a.jpg", "q/b.jpg"], np.eye(2, 4, dtype=np.float32))
        >>> sorted(read_hloc_global_features(path)[0])
        ['db/a.jpg', 'q/b.jpg']
    """
    h5py = _h5py()
    x = np.asarray(vectors)
    if x.ndim != 2 or len(x) != len(names):
        raise ShapeError("hloc global features", x.shape, f"({len(names)}, D)")
    if len(set(names)) != len(names):
        twice = next(n for i, n in enumerate(names) if n in names[:i])
        raise DatasetError(f"hloc global features: image names must be unique, {twice!r} is given twice")
    if image_sizes is not None and len(image_sizes) != len(names):
        raise ShapeError("image_sizes", (len(image_sizes),), f"({len(names)},)")
    x = x.astype(np.float16 if as_half else np.float32)
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with h5py.File(str(path), "a", libver="latest") as handle:
            for i, name in enumerate(names):
                if name in handle:
                    del handle[name]
                group = handle.create_group(name)
                group.create_dataset(key, data=x[i])
                if image_sizes is not None:
                    group.create_dataset("image_size", data=np.asarray(image_sizes[i], dtype=np.int64))
    except OSError as exc:
        raise OutputError(f"{path}: cannot write the hloc feature file ({exc}); choose a writable location "
                          "or remove a file that is not HDF5") from exc
    logger.info("wrote %d global descriptors (%d-D, %s) to %s", len(names), x.shape[1], x.dtype, path)
    return path


def read_hloc_global_features(path: str | os.PathLike[str], names: Sequence[str] | None = None,
                              key: str = HLOC_KEY) -> tuple[list[str], np.ndarray]:
    """Read an hloc global-feature file: ``(names, (N, D) float32 vectors)``.

    Args:
        path: the ``.h5`` file (written by hloc's ``extract_features`` or by
            :func:`write_hloc_global_features`).
        names: read only these images, in this order (default: every image in the file,
            in HDF5 order).
        key: the dataset name.

    Raises:
        DatasetError: missing or non-HDF5 file, an image without ``key``, a name not in
            the file, or descriptors of different lengths.

    Example:
        >>> import tempfile, numpy as np
        >>> path = Path(tempfile.mkdtemp()) / "feats.h5"
        >>> _ = write_hloc_global_features(path, ["a.jpg"], np.ones((1, 3)), as_half=False)
        >>> read_hloc_global_features(path)[1].tolist()
        [[1.0, 1.0, 1.0]]
    """
    h5py = _h5py()
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such hloc feature file")
    try:
        handle = h5py.File(str(path), "r")
    except OSError as exc:
        raise DatasetError(f"{path}: not an HDF5 file ({exc}); expected hloc global features") from exc
    with handle:
        if names is None:
            found: list[str] = []

            def visit(name: str, obj: Any) -> None:
                if isinstance(obj, h5py.Dataset) and name.rsplit("/", 1)[-1] == key:
                    found.append(obj.parent.name.strip("/"))

            handle.visititems(visit)
            names = found
            if not names:
                raise DatasetError(f"{path}: no '{key}' dataset in any group; this is not an hloc global-feature "
                                   "file (local features have 'keypoints'/'descriptors')")
        vectors: list[np.ndarray] = []
        for name in names:
            if name not in handle:
                raise DatasetError(f"{path}: no image named {name!r} (the file has e.g. {_example(handle)!r})")
            group = handle[name]
            if not isinstance(group, h5py.Group) or key not in group:
                raise DatasetError(f"{path}: {name!r} has no '{key}' dataset; expected hloc global features")
            vector = np.asarray(group[key][()], dtype=np.float32).reshape(-1)
            if vectors and vector.shape != vectors[0].shape:
                raise DatasetError(f"{path}: {name!r} has a {vector.shape[0]}-D descriptor, "
                                   f"{names[0]!r} a {vectors[0].shape[0]}-D one")
            vectors.append(vector)
    return list(names), np.stack(vectors) if vectors else np.zeros((0, 0), np.float32)


def _example(handle: Any) -> str:
    for name in handle:
        return str(name)
    return ""


class HlocGlobalFeatures:
    """Descriptors from an hloc global-feature file, as a :class:`~nightday.retrieve.Localizer` encoder.

    "Encoding" an image looks its name up in the file(s), so nightday can localize with
    hloc's NetVLAD / OpenIBL / CosPlace features. Images are given by name (the names
    hloc stored, e.g. ``db/0001.jpg``); a path is looked up by its POSIX form. A file holds
    one descriptor per image, so neither translation nor dual evaluation apply: use
    ``Localizer(HlocGlobalFeatures(...), pca_dim=None).localize(names, dual=False)``.

    Args:
        paths: one or more ``.h5`` files (e.g. the database's and the queries').
        key: the dataset name.

    Raises:
        DatasetError: unreadable files, or a name in two files.

    Example:
        >>> import tempfile, numpy as np
        >>> path = Path(tempfile.mkdtemp()) / "feats.h5"
        >>> _ = write_hloc_global_features(path, ["a.jpg", "b.jpg"], np.eye(2, dtype=np.float32))
        >>> HlocGlobalFeatures(path).encode("b.jpg").tolist()
        [0.0, 1.0]
    """

    #: Tells the Localizer that images are names looked up in a file, not pixels.
    reads_names = True

    def __init__(self, *paths: str | os.PathLike[str], key: str = HLOC_KEY) -> None:
        if not paths:
            raise ConfigError("HlocGlobalFeatures needs at least one .h5 file")
        self.paths = [Path(p) for p in paths]
        self.key = key
        self._rows: dict[str, int] = {}
        chunks = []
        for path in self.paths:
            names, vectors = read_hloc_global_features(path, key=key)
            for name in names:
                if name in self._rows:
                    raise DatasetError(f"{path}: image {name!r} is also in another of {[str(p) for p in self.paths]}")
                self._rows[name] = len(self._rows)
            chunks.append(vectors)
        dims = {c.shape[1] for c in chunks}
        if len(dims) != 1:
            raise DatasetError(f"{[str(p) for p in self.paths]}: descriptors of different lengths {sorted(dims)}")
        self.vectors = np.concatenate(chunks)
        self.dim = dims.pop()

    @property
    def names(self) -> list[str]:
        """Every image name in the file(s).

        Example:
            >>> import tempfile, numpy as np
            >>> path = Path(tempfile.mkdtemp()) / "feats.h5"
            >>> _ = write_hloc_global_features(path, ["db/1.jpg", "db/2.jpg"], np.eye(2, dtype=np.float32))
            >>> HlocGlobalFeatures(path).names
            ['db/1.jpg', 'db/2.jpg']
        """
        return list(self._rows)

    def _row(self, image: ImageLike) -> int:
        if isinstance(image, (str, os.PathLike)):
            for name in (str(image), Path(image).as_posix()):
                if name in self._rows:
                    return self._rows[name]
            raise DatasetError(f"{[str(p) for p in self.paths]}: no descriptor for {str(image)!r} "
                               f"(names look like {next(iter(self._rows), '')!r})")
        raise ConfigError("HlocGlobalFeatures looks descriptors up by image name; it cannot encode pixels "
                          f"(got {type(image).__name__}). Translate the images before hloc extracts them, "
                          "or pass names")

    def encode(self, image: ImageLike) -> np.ndarray:
        """The stored descriptor of the image named ``image`` (float32).

        Example:
            >>> import tempfile, numpy as np
            >>> path = Path(tempfile.mkdtemp()) / "feats.h5"
            >>> _ = write_hloc_global_features(path, ["db/1.jpg"], np.ones((1, 2), np.float32))
            >>> HlocGlobalFeatures(path).encode(Path("db") / "1.jpg").tolist()  # a path is looked up by its POSIX form
            [1.0, 1.0]
        """
        return self.vectors[self._row(image)].copy()

    def encode_many(self, images: Sequence[ImageLike], workers: int | None = None,
                    progress: bool | None = None) -> np.ndarray:
        """The stored descriptors of the named images, ``(N, D)`` float32.

        Example:
            >>> import tempfile, numpy as np
            >>> path = Path(tempfile.mkdtemp()) / "feats.h5"
            >>> _ = write_hloc_global_features(path, ["a.jpg", "b.jpg"], np.eye(2, dtype=np.float32))
            >>> HlocGlobalFeatures(path).encode_many(["b.jpg", "a.jpg"]).tolist()
            [[0.0, 1.0], [1.0, 0.0]]
        """
        image_sequence(images)
        return self.vectors[[self._row(image) for image in images]] if len(images) else \
            np.zeros((0, self.dim), np.float32)

    def __repr__(self) -> str:
        return f"HlocGlobalFeatures({len(self._rows)} x {self.dim} from {[str(p) for p in self.paths]})"
