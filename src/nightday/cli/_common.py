"""Helpers shared by the subcommands: collecting images, resumable per-item caches."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from nightday.errors import DatasetError
from nightday.io import IMAGE_SUFFIXES, atomic_write, list_images


def collect_images(inputs: list[str]) -> tuple[list[Path], list[str]]:
    """Expand files and directories into image paths and their stable names.

    A directory's images are named relative to it; a file by its own name.

    Raises:
        DatasetError: an input does not exist, or nothing was found.
    """
    paths: list[Path] = []
    names: list[str] = []
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            for image in list_images(path):
                paths.append(image)
                names.append(image.relative_to(path).as_posix())
        elif path.is_file():
            paths.append(path)
            names.append(path.name)
        else:
            raise DatasetError(f"{path}: no such file or directory")
    if not paths:
        raise DatasetError(f"no images found in {', '.join(inputs)} (looked for {', '.join(IMAGE_SUFFIXES)})")
    if len(set(names)) != len(names):
        raise DatasetError("two inputs have the same name; pass their common parent directory instead")
    return paths, names


class VectorCache:
    """One ``.npy`` file per named item in a folder, written atomically: a job resumes from it."""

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
