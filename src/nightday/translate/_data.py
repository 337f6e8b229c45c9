"""Unpaired day/night image folders with the paper's augmentation, deterministic per (seed, epoch, item)."""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from nightday.errors import ConfigError, DatasetError, ImageReadError
from nightday.io import atomic_write, list_images, read_rgb

__all__ = ["UnpairedImages", "scan_images", "augment", "denoised_copies"]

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


def denoised_copies(images: Sequence[str | os.PathLike[str]], folder: str | os.PathLike[str], method: str,
                    strength: float | None = None, clip_highlights: int | None = None) -> list[Path]:
    """Each image passed once through a translator's classical pre-step, saved as a file in ``folder``.

    A translator with ``denoise="nlm"`` only ever sees denoised night images, so its training
    night images must be denoised the same way; doing it once, on disk, keeps that cost out of
    every epoch. Copies already in ``folder`` are kept (a stopped job resumes), and
    ``folder/denoise.json`` records the pre-step, so a folder written with another one is
    refused instead of silently mixed. Each copy keeps its source's file name and format (a
    JPEG source is written as JPEG at PIL's default quality, as the shipped ``"gardens-point"``
    recipe was trained); sources sharing a name are numbered.

    Args:
        images: the night image files.
        folder: where the copies go (created).
        method, strength: the pre-step, as :func:`nightday.retrieve.denoise` takes them.
        clip_highlights: then values above this level clipped
            (:func:`nightday.retrieve.clip_highlights`; ``None``: off).

    Returns:
        The copies' paths, in the order of ``images``.

    Raises:
        ConfigError: ``folder`` holds copies made with another pre-step, or ``method`` is unknown.
        ImageReadError: an image cannot be read (named).

    Example:
        >>> import tempfile, pathlib, numpy as np
        >>> from PIL import Image
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> Image.fromarray(np.full((16, 16, 3), 90, np.uint8)).save(d / "n.png")
        >>> [p.name for p in denoised_copies([d / "n.png"], d / "denoised", "gaussian", 1.0)]
        ['n.png']
    """
    from nightday._preprocess import check_clip_highlights, check_denoise, pre_step

    value = check_denoise(method, strength)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    record_path = folder / "denoise.json"
    record: dict[str, object] = {"method": method, "strength": value}
    if check_clip_highlights(clip_highlights) is not None:
        record["clip_highlights"] = clip_highlights  # absent when off: folders of earlier versions stay valid
    if record_path.is_file():
        found = json.loads(record_path.read_text(encoding="utf-8"))
        if found != record:
            raise ConfigError(f"{folder} holds night images denoised with {found}, not {record}; "
                              "remove it or give another folder")
    else:
        with atomic_write(record_path, "w") as handle:  # several processes of one run may race here
            json.dump(record, handle)
    paths = [Path(p) for p in images]
    names = [p.name for p in paths]
    if len(set(names)) != len(names):
        names = [f"{i:05d}_{name}" for i, name in enumerate(names)]
    out = []
    made = 0
    for path, name in zip(paths, names):
        target = folder / name
        if not target.is_file():
            denoised = Image.fromarray(pre_step(read_rgb(path), method, strength,  # type: ignore[arg-type]
                                                clip_highlights))
            with atomic_write(target) as handle:
                denoised.save(handle, format=Image.registered_extensions().get(target.suffix.lower(), "PNG"))
            made += 1
        out.append(target)
    logger.info("night pre-step %s: %d images denoised into %s, %d already there", record, made, folder,
                len(out) - made)
    return out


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
        """Select the epoch whose permutation and augmentations ``__getitem__`` returns.

        Example:
            >>> import tempfile, pathlib, numpy as np, torch
            >>> from PIL import Image
            >>> root = pathlib.Path(tempfile.mkdtemp())
            >>> Image.fromarray(np.arange(40 * 50 * 3, dtype=np.uint8).reshape(40, 50, 3)).save(root / "a.png")
            >>> data = UnpairedImages([root / "a.png"], [root / "a.png"], load_size=40, fine_size=16)
            >>> first = data[0]["day"]
            >>> data.set_epoch(1)
            >>> torch.equal(data[0]["day"], first)  # another epoch, another crop
            False
            >>> data.set_epoch(0)
            >>> torch.equal(data[0]["day"], first)  # and the same one back
            True
        """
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
