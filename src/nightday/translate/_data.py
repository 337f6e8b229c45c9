"""Unpaired day/night image folders with the paper's augmentation, deterministic per (seed, epoch, item)."""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from nightday.errors import DatasetError, ImageReadError
from nightday.io import list_images, read_rgb

__all__ = ["UnpairedImages", "scan_images", "augment"]

logger = logging.getLogger(__name__)


def scan_images(folders: Sequence[str | os.PathLike[str]], domain: str) -> tuple[list[Path], list[str]]:
    """Readable images of one domain from folders (or single image files), and the rejected files.

    Every file is decoded once (JPEG in draft mode, cheap) so that a corrupt image is
    found here, named and skipped, instead of failing mid-training.

    Raises:
        DatasetError: a folder is missing, or no readable image is left.

    Example:
        >>> import tempfile, pathlib, numpy as np
        >>> from PIL import Image
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(d / "ok.png")
        >>> _ = (d / "bad.jpg").write_bytes(b"not an image")
        >>> good, bad = scan_images([d], "night")
        >>> [p.name for p in good], len(bad)
        (['ok.png'], 1)
    """
    if not folders:
        raise DatasetError(f"no {domain} folder given")
    good: list[Path] = []
    bad: list[str] = []
    for folder in folders:
        candidates = [Path(folder)] if Path(folder).is_file() else list_images(folder)
        for path in candidates:
            try:
                with Image.open(path) as img:
                    img.draft("RGB", (64, 64))
                    img.load()
                good.append(path)
            except Exception as exc:  # noqa: BLE001 - any decoder failure means "skip this file"
                logger.warning("skipping unreadable %s image %s: %s", domain, path, exc)
                bad.append(f"{path}: {exc}")
    if not good:
        raise DatasetError(f"no readable {domain} images in {', '.join(map(str, folders))}")
    return good, bad


def augment(rgb: np.ndarray, load_size: int, fine_size: int, flip: bool, rng: np.random.Generator) -> torch.Tensor:
    """Resize the shorter side to ``load_size`` (bicubic), random ``fine_size`` crop, random
    horizontal flip; returns ``(3, fine, fine)`` float32 in [-1, 1].

    Example:
        >>> import numpy as np
        >>> augment(np.zeros((60, 80, 3), np.uint8), 40, 32, True, np.random.default_rng(0)).shape
        torch.Size([3, 32, 32])
    """
    h, w = rgb.shape[:2]
    scale = load_size / min(h, w)
    size = (max(fine_size, round(w * scale)), max(fine_size, round(h * scale)))
    img = Image.fromarray(rgb).resize(size, Image.Resampling.BICUBIC)
    arr = np.asarray(img)
    top = int(rng.integers(0, arr.shape[0] - fine_size + 1))
    left = int(rng.integers(0, arr.shape[1] - fine_size + 1))
    arr = arr[top : top + fine_size, left : left + fine_size]
    if flip and rng.random() < 0.5:
        arr = arr[:, ::-1]
    return torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1).float().div(127.5).sub(1.0)


class UnpairedImages(torch.utils.data.Dataset):  # type: ignore[type-arg]
    """Unpaired samples of domain 0 (day) and domain 1 (night).

    An epoch has ``max(len(day), len(night))`` items; each domain is shuffled by a
    permutation drawn from ``(seed, epoch)``, and each item's crop and flip from
    ``(seed, epoch, index)``. The data seen at any step is therefore a pure function
    of the seed and the step, which is what makes resumed runs exact.

    Args:
        day: folders of day images.
        night: folders of night images.
        load_size, fine_size, flip: the augmentation (286 / 256 / True in the paper).
        seed: base seed.

    Example:
        >>> import tempfile, pathlib, numpy as np
        >>> from PIL import Image
        >>> root = pathlib.Path(tempfile.mkdtemp())
        >>> for name in ("day", "night"):
        ...     (root / name).mkdir()
        ...     Image.fromarray(np.zeros((40, 50, 3), np.uint8)).save(root / name / "a.png")
        >>> data = UnpairedImages([root / "day"], [root / "night"], load_size=36, fine_size=32)
        >>> data[0]["day"].shape
        torch.Size([3, 32, 32])
    """

    def __init__(self, day: Sequence[str | os.PathLike[str]], night: Sequence[str | os.PathLike[str]], load_size: int = 286,
                 fine_size: int = 256, flip: bool = True, seed: int = 0) -> None:
        if fine_size > load_size:
            raise DatasetError(f"fine_size {fine_size} is larger than load_size {load_size}")
        self.paths = [scan_images(day, "day"), scan_images(night, "night")]
        self.skipped = [b for _, bad in self.paths for b in bad]
        self.files = [p for p, _ in self.paths]
        self.load_size, self.fine_size, self.flip, self.seed = load_size, fine_size, flip, seed
        self.epoch = 0
        self._warned_small: set[str] = set()

    def __len__(self) -> int:
        return max(len(self.files[0]), len(self.files[1]))

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose permutation and augmentations ``__getitem__`` returns."""
        self.epoch = int(epoch)

    def _order(self, domain: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, self.epoch, domain])
        return rng.permutation(len(self.files[domain]))

    def __getitem__(self, index: int) -> dict[str, torch.Tensor | str]:
        sample: dict[str, torch.Tensor | str] = {}
        for domain, key in ((0, "day"), (1, "night")):
            order = self._order(domain)
            path = self.files[domain][int(order[index % len(order)])]
            rng = np.random.default_rng([self.seed, self.epoch, index, domain])
            try:
                rgb = read_rgb(path)
            except ImageReadError as exc:  # became unreadable after the scan
                raise DatasetError(f"{path}: {exc}") from exc
            if min(rgb.shape[:2]) < self.load_size and str(path) not in self._warned_small:
                self._warned_small.add(str(path))
                logger.warning("%s (%dx%d) is smaller than load_size %d: upscaled before cropping", path,
                               rgb.shape[1], rgb.shape[0], self.load_size)
            sample[key] = augment(rgb, self.load_size, self.fine_size, self.flip, rng)
            sample[f"{key}_path"] = str(path)
        return sample
