"""A folder of per-item vectors written atomically: what resumable nightday jobs build on."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from nightday.io import atomic_write

__all__ = ["VectorCache"]


class VectorCache:
    """One ``.npy`` file per named item in a folder, written atomically: a job resumes from it.

    Example:
        >>> import tempfile
        >>> cache = VectorCache(tempfile.mkdtemp())
        >>> cache.put("a.jpg", np.ones(3))
        >>> cache.has("a.jpg"), cache.get("a.jpg").tolist()
        (True, [1.0, 1.0, 1.0])
    """

    def __init__(self, folder: str | os.PathLike[str]) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def _path(self, name: str) -> Path:
        digest = hashlib.sha1(name.encode()).hexdigest()[:16]
        return self.folder / f"{digest}.npy"

    def has(self, name: str) -> bool:
        return self._path(name).is_file()

    def get(self, name: str) -> np.ndarray:
        return np.load(self._path(name), allow_pickle=False)

    def put(self, name: str, vector: np.ndarray) -> None:
        with atomic_write(self._path(name)) as handle:
            np.save(handle, np.asarray(vector, dtype=np.float32))
