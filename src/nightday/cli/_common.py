"""Helpers shared by the subcommands: collecting images, resumable per-item caches."""

from __future__ import annotations

from pathlib import Path

from nightday.errors import DatasetError
from nightday.io import IMAGE_SUFFIXES, list_images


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


__all__ = ["collect_images"]
