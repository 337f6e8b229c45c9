"""Dense SIFT with VLFeat's ``vl_dsift``/``vl_phow`` algorithm, written with OpenCV.

The default backend (``"opencv"``) reimplements VLFeat 0.9.21's flat-window dense
SIFT step by step (gradients, fast atan2/sqrt, linear orientation binning,
separable triangular pooling, Gaussian-window bin weights, normalise / clamp /
normalise, ``uint8`` quantisation, contrast zeroing), so its descriptors match
``vl_phow`` to within one quantisation step. The ``"opencv-sift"`` backend calls
``cv2.SIFT.compute`` on the same grid; it is slow and only approximately equal, and
is kept as an independent reference.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from nightday.errors import ConfigError, ImageTooSmallError, ShapeError

__all__ = ["DenseSiftConfig", "DenseSiftFeatures", "DenseSIFT", "dense_sift", "phow_grid", "resolve_device",
           "check_footprint"]

logger = logging.getLogger(__name__)

Backend = Literal["torch", "opencv", "opencv-sift"]
#: The dense SIFT backends, fastest first.
BACKENDS: tuple[Backend, ...] = ("torch", "opencv", "opencv-sift")
_EPS_F32 = np.float32(np.finfo(np.float32).eps)
_NUM_ORIENTATIONS = 8
_NUM_SPATIAL = 4


@dataclass(frozen=True)
class DenseSiftConfig:
    """Parameters of PHOW-style multi-scale dense SIFT.

    The defaults reproduce the DenseVLAD reference (cyvlfeat's ``phow(gray,
    fast=True, sizes=(4, 6, 8, 10), step=2)`` on VLFeat 0.9.21).

    Args:
        sizes: spatial bin sizes in pixels, one descriptor grid per size. All grids
            share their centres (VLFeat's ``floor(1 + 1.5 * (max(sizes) - size))``
            offset).
        step: grid step in pixels.
        magnification: pre-smoothing is a Gaussian of sigma ``size / magnification``.
        window_size: sigma of the Gaussian window in bin units. cyvlfeat's ``phow``
            does not forward its own ``window_size`` to ``dsift``, so the reference
            uses VLFeat's default 2.0 (measured: the reference contrasts match 2.0 to
            1e-6 and not 1.5). MATLAB ``vl_phow`` passes 1.5.
        contrast_threshold: descriptors whose contrast (VLFeat frame ``norm``) is
            below this are set to zero but kept.

    Example:
        >>> DenseSiftConfig().sizes
        (4, 6, 8, 10)
    """

    sizes: tuple[int, ...] = (4, 6, 8, 10)
    step: int = 2
    magnification: float = 6.0
    window_size: float = 2.0
    contrast_threshold: float = 0.005

    def __post_init__(self) -> None:
        if not self.sizes or any(int(s) != s or s < 1 for s in self.sizes):
            raise ConfigError(f"sizes must be positive integers, got {self.sizes!r}")
        if int(self.step) != self.step or self.step < 1:
            raise ConfigError(f"step must be a positive integer, got {self.step!r}")
        if self.magnification <= 0 or self.window_size <= 0:
            raise ConfigError("magnification and window_size must be positive")

    def offset(self, size: int) -> int:
        """Grid offset (0-based) of the grid of ``size``; all grids then share centres.

        Example:
            >>> config = DenseSiftConfig()  # bin sizes 4, 6, 8, 10
            >>> [config.offset(size) for size in config.sizes]
            [10, 7, 4, 1]
        """
        return int(math.floor(1 + 1.5 * (max(self.sizes) - size)))

    @property
    def min_image_side(self) -> int:
        """Smallest image side for which every scale yields at least one descriptor.

        Example:
            >>> import numpy as np
            >>> config = DenseSiftConfig(sizes=(4,))
            >>> DenseSiftConfig().min_image_side, config.min_image_side
            (32, 14)
            >>> len(dense_sift(np.zeros((14, 14), np.float32), config))  # one descriptor at the smallest side
            1
        """
        return max(self.offset(s) + 3 * s + 1 for s in self.sizes)


@dataclass
class DenseSiftFeatures:
    """Dense SIFT output, in VLFeat's frame order (per size, rows of x-fastest frames).

    Attributes:
        keypoints: ``(N, 2)`` float32 descriptor centres as ``(x, y)`` 0-based pixels.
        sizes: ``(N,)`` float32 spatial bin size of each descriptor.
        contrast: ``(N,)`` float32 VLFeat contrast (``norm`` of the frame).
        descriptors_by_bin: ``(128, N)`` uint8, row ``o + 8 * (bx + 4 * by)``: the layout
            the computation produces (one contiguous row per bin); DenseVLAD works on it.
            The property ``descriptors`` gives the ``(N, 128)`` rows (made on first access).

    Example:
        >>> import numpy as np
        >>> f = dense_sift(np.zeros((40, 40), np.float32))
        >>> f.descriptors_by_bin.shape[0], f.descriptors.shape[1], len(f) == len(f.keypoints)
        (128, 128, True)
    """

    keypoints: np.ndarray
    sizes: np.ndarray
    contrast: np.ndarray
    descriptors_by_bin: np.ndarray

    @property
    def descriptors(self) -> np.ndarray:
        """``(N, 128)`` uint8 descriptors, layout ``o + 8 * (bx + 4 * by)``.

        Example:
            >>> import numpy as np
            >>> f = dense_sift(np.random.default_rng(0).random((40, 40), dtype=np.float32))
            >>> rows = f.descriptors
            >>> rows.shape == (len(f), 128), np.array_equal(rows[3], f.descriptors_by_bin[:, 3]), f.descriptors is rows
            (True, True, True)
        """
        cached = self.__dict__.get("_rows")
        if cached is None:
            cached = np.ascontiguousarray(self.descriptors_by_bin.T)
            self.__dict__["_rows"] = cached
        return cached

    def __len__(self) -> int:
        return int(self.descriptors_by_bin.shape[1])


def phow_grid(height: int, width: int, config: DenseSiftConfig = DenseSiftConfig()) -> list[tuple[int, int, int, int]]:
    """Per size: ``(size, offset, frames_y, frames_x)`` of the dense grid.

    Example:
        >>> [g[2] * g[3] for g in phow_grid(480, 640)]
        [70761, 70224, 69156, 68625]
    """
    grid = []
    for size in config.sizes:
        off = config.offset(size)
        span = 3 * size  # frame size minus one
        nx = (width - 1 - off - span) // config.step + 1 if width - 1 - off - span >= 0 else 0
        ny = (height - 1 - off - span) // config.step + 1 if height - 1 - off - span >= 0 else 0
        grid.append((size, off, ny, nx))
    return grid


def _gaussian_kernel(sigma: float) -> np.ndarray:
    # scipy.ndimage.gaussian_filter's kernel: truncate 4.0, radius int(4 sigma + 0.5).
    radius = int(4.0 * sigma + 0.5)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    kernel = np.exp(-0.5 * (x / sigma) ** 2)
    return (kernel / kernel.sum()).astype(np.float32)


def _fast_atan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    # VLFeat vl_fast_atan2_f: a rational approximation, reproduced for bit-faithful binning.
    abs_y = np.abs(y) + _EPS_F32
    sign = np.where(x >= 0, np.float32(1), np.float32(-1))
    r = (x - sign * abs_y) / (sign * x + abs_y)
    angle = np.where(x >= 0, np.float32(np.pi / 4), np.float32(3 * np.pi / 4))
    angle += (np.float32(0.1821) * r * r - np.float32(0.9675)) * r
    return np.where(y < 0, -angle, angle)


def _fast_sqrt(x: np.ndarray) -> np.ndarray:
    # VLFeat vl_fast_sqrt_f: x * (inverse sqrt from the 0x5f3759df guess + two Newton steps).
    x = np.ascontiguousarray(x, dtype=np.float32)
    half = np.float32(0.5) * x
    guess = (np.int32(0x5F3759DF) - (x.view(np.int32) >> 1)).view(np.float32)
    guess = guess * (np.float32(1.5) - half * guess * guess)
    guess = guess * (np.float32(1.5) - half * guess * guess)
    return np.where(x < np.float32(1e-8), np.float32(0), x * guess)


def _window_mean(size: int, index: int, window_size: float) -> np.float32:
    # VLFeat _vl_dsift_get_bin_window_mean.
    delta = np.float32(size * (index - 0.5 * (_NUM_SPATIAL - 1)))
    sigma = np.float32(size) * np.float32(window_size)
    xs = np.arange(-size + 1, size, dtype=np.float32)
    z = (xs - delta) / sigma
    return np.float32(np.exp(np.float32(-0.5) * z * z).astype(np.float32).sum() / (2 * size - 1))


def _orientation_maps(image: np.ndarray) -> np.ndarray:
    """Gradient magnitude split between the two nearest of 8 orientations: planar ``(8, H, W)``."""
    h, w = image.shape
    gx = np.empty_like(image)
    gy = np.empty_like(image)
    gx[:, 1:-1] = np.float32(0.5) * (image[:, 2:] - image[:, :-2])
    gx[:, 0] = image[:, 1] - image[:, 0]
    gx[:, -1] = image[:, -1] - image[:, -2]
    gy[1:-1] = np.float32(0.5) * (image[2:] - image[:-2])
    gy[0] = image[1] - image[0]
    gy[-1] = image[-1] - image[-2]
    angle = _fast_atan2(gy, gx)
    magnitude = _fast_sqrt(gx * gx + gy * gy)
    two_pi = np.float32(2 * np.pi)
    angle -= two_pi * np.floor(angle / two_pi)  # vl_mod_2pi_f
    nt = angle * np.float32(_NUM_ORIENTATIONS / (2 * np.pi))
    lower = np.floor(nt)
    frac = nt - lower
    plane = h * w
    flat = np.arange(plane)
    lower_bin = lower.astype(np.intp).ravel() % _NUM_ORIENTATIONS
    maps = np.zeros(_NUM_ORIENTATIONS * plane, dtype=np.float32)
    high = frac * magnitude
    maps[lower_bin * plane + flat] = (magnitude - high).ravel()  # (1 - frac) * mod, as VLFeat up to rounding
    maps[((lower_bin + 1) % _NUM_ORIENTATIONS) * plane + flat] = high.ravel()
    return maps.reshape(_NUM_ORIENTATIONS, h, w)


def _normalize_quantize(raw: np.ndarray, out: np.ndarray, chunk: int = 4096) -> None:
    """VLFeat's L2 / clamp 0.2 / L2, then ``min(512 x, 255)`` truncated to uint8.

    ``raw`` is bin-major ``(128, N)`` (one column per frame) and is overwritten; the
    work goes in cache-sized column blocks.
    """
    for start in range(0, raw.shape[1], chunk):
        block = raw[:, start : start + chunk]
        n1 = _fast_sqrt(np.einsum("ij,ij->j", block, block)) + _EPS_F32
        block /= n1
        np.minimum(block, np.float32(0.2), out=block)
        n2 = _fast_sqrt(np.einsum("ij,ij->j", block, block)) + _EPS_F32
        block /= n2
        block *= np.float32(512.0)
        np.minimum(block, np.float32(255.0), out=block)
        out[:, start : start + chunk] = block  # float -> uint8 truncates, like the C cast


def _presmooth(gray: np.ndarray, size: int, config: DenseSiftConfig) -> np.ndarray:
    """phow's per-scale pre-smoothing: scipy-style Gaussian of sigma ``size / magnification``."""
    kernel = _gaussian_kernel(size / config.magnification)
    return cv2.sepFilter2D(gray, cv2.CV_32F, kernel, kernel, borderType=cv2.BORDER_REFLECT)


def _grid_keypoints(size: int, off: int, ny: int, nx: int, step: int) -> np.ndarray:
    """Descriptor centres ``(x, y)`` of one scale's grid, x fastest (VLFeat's frame order)."""
    ys = off + 1.5 * size + step * np.arange(ny, dtype=np.float32)
    xs = off + 1.5 * size + step * np.arange(nx, dtype=np.float32)
    return np.stack(np.broadcast_arrays(xs[None, :], ys[:, None]), axis=-1).reshape(-1, 2).astype(np.float32)


def _dsift_one_scale(
    gray: np.ndarray, size: int, off: int, ny: int, nx: int, config: DenseSiftConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One scale of dense SIFT: keypoints, contrast and bin-major ``(128, N)`` uint8 descriptors."""
    step = config.step
    maps = _orientation_maps(_presmooth(gray, size, config))
    taps = np.arange(-size + 1, size, dtype=np.float32)
    triangle = ((size - np.abs(taps)) / np.float32(size * size)).astype(np.float32)
    # Pool each orientation plane and write every (by, bx) sample grid as one contiguous
    # row of the bin-major result: no per-frame scatter.
    weights = [_window_mean(size, i, config.window_size) * np.float32(size) for i in range(_NUM_SPATIAL)]
    raw = np.empty((_NUM_SPATIAL, _NUM_SPATIAL, _NUM_ORIENTATIONS, ny, nx), dtype=np.float32)
    # When the bin size is a multiple of the step, every bin centre of this scale lies on
    # the same sub-grid: keep only that sub-grid of each pooled plane (contiguous reads).
    decimate = size % step == 0
    for o in range(_NUM_ORIENTATIONS):
        pooled = cv2.sepFilter2D(maps[o], cv2.CV_32F, triangle, triangle, borderType=cv2.BORDER_REPLICATE)
        if decimate:
            phase = off % step
            pooled = np.ascontiguousarray(pooled[phase::step, phase::step])
        for by in range(_NUM_SPATIAL):
            y0 = off + by * size
            rows = pooled[y0 // step : y0 // step + ny] if decimate else pooled[y0 : y0 + step * ny : step]
            for bx in range(_NUM_SPATIAL):
                x0 = off + bx * size
                cells = rows[:, x0 // step : x0 // step + nx] if decimate else rows[:, x0 : x0 + step * nx : step]
                np.multiply(cells, weights[bx] * weights[by], out=raw[by, bx, o])
    by_bin = raw.reshape(_NUM_SPATIAL * _NUM_SPATIAL * _NUM_ORIENTATIONS, ny * nx)  # row o + 8 (bx + 4 by)
    frame_side = 3 * size + 1
    contrast = (by_bin.sum(axis=0, dtype=np.float32) / np.float32(frame_side * frame_side)).astype(np.float32)
    descriptors = np.empty(by_bin.shape, dtype=np.uint8)
    _normalize_quantize(by_bin, descriptors)
    descriptors[:, contrast < config.contrast_threshold] = 0
    return _grid_keypoints(size, off, ny, nx, step), contrast, descriptors


def _dsift_opencv_sift(
    gray: np.ndarray, size: int, off: int, ny: int, nx: int, config: DenseSiftConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Literal ``cv2.SIFT.compute`` on the PHOW grid (reference backend)."""
    smoothed = _presmooth(gray, size, config)
    keypoints = _grid_keypoints(size, off, ny, nx, config.step)
    # OpenCV's descriptor bin width is 3 * (kp.size / 2): size / 1.5 gives ``size`` pixels.
    cv_kps = [cv2.KeyPoint(float(x), float(y), size / 1.5, 0.0) for x, y in keypoints]
    image8 = np.clip(smoothed * 255.0 + 0.5, 0, 255).astype(np.uint8)
    sift = cv2.SIFT_create(sigma=0.5)  # type: ignore[attr-defined]  # the image is already smoothed to this scale
    _, desc = sift.compute(image8, cv_kps)
    desc = desc.reshape(-1, _NUM_SPATIAL, _NUM_SPATIAL, _NUM_ORIENTATIONS)
    # OpenCV measures angles with y pointing up: theta_cv = -theta_vl.
    desc = desc[..., (-np.arange(_NUM_ORIENTATIONS)) % _NUM_ORIENTATIONS]
    desc = np.clip(desc.reshape(-1, 128), 0, 255).astype(np.uint8)
    contrast = np.full(len(desc), np.inf, dtype=np.float32)
    return keypoints, contrast, np.ascontiguousarray(desc.T)


def check_footprint(height: int, width: int, config: DenseSiftConfig, what: str = "image",
                    hint: str | None = None) -> None:
    """Raise :class:`~nightday.errors.ImageTooSmallError` unless every scale has a descriptor.

    ``hint`` replaces the error's advice (default: a larger image or smaller sizes).

    Example:
        >>> check_footprint(40, 40, DenseSiftConfig())
    """
    side = config.min_image_side
    if min(height, width) < side:
        raise ImageTooSmallError(
            f"{what} of {width}x{height} pixels is smaller than one dense SIFT footprint "
            f"({side}x{side} for sizes {config.sizes}); {hint or 'use a larger image or smaller sizes'}"
        )


def resolve_device(device: object) -> str:
    """Check a torch device name for the ``"torch"`` backend; ``None`` means CPU.

    Raises:
        ConfigError: not a device name, or a device this machine does not have.

    Example:
        >>> resolve_device(None)
        'cpu'
    """
    if device is None:
        return "cpu"
    import torch

    try:
        dev = torch.device(device)  # type: ignore[call-overload]
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"device {device!r} is not a torch device name ({exc}); use 'cpu', 'cuda' or 'mps'") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} is not available: torch.cuda.is_available() is False; use 'cpu'")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError(f"device {device!r} is not available: this machine has {torch.cuda.device_count()} GPU(s)")
    if dev.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise ConfigError(f"device {device!r} is not available on this machine; use 'cpu'")
    return str(dev)


def _dsift_torch(gray: np.ndarray, config: DenseSiftConfig, device: str) -> DenseSiftFeatures:
    import torch

    from nightday.vlad._torch import dense_sift_torch

    with torch.no_grad():
        desc, contrast = dense_sift_torch(torch.from_numpy(gray)[None].to(device), config)
    h, w = gray.shape
    grid = phow_grid(h, w, config)
    return DenseSiftFeatures(
        keypoints=np.concatenate([_grid_keypoints(size, off, ny, nx, config.step) for size, off, ny, nx in grid]),
        sizes=np.concatenate([np.full(ny * nx, size, np.float32) for size, _, ny, nx in grid]),
        contrast=contrast[0].cpu().numpy(),
        descriptors_by_bin=np.ascontiguousarray(desc[0].to(torch.uint8).cpu().numpy().T),
    )


def dense_sift(
    gray: np.ndarray, config: DenseSiftConfig = DenseSiftConfig(), backend: Backend = "torch",
    device: str | None = None,
) -> DenseSiftFeatures:
    """Multi-scale dense SIFT of a gray image, as VLFeat's ``vl_phow`` computes it.

    Args:
        gray: ``(H, W)`` image, float in [0, 1] (as the reference) or ``uint8``
            (divided by 255).
        config: grid, scales and thresholds.
        backend: ``"torch"`` (VLFeat's algorithm as torch operations, default),
            ``"opencv"`` (VLFeat's algorithm with OpenCV/numpy) or ``"opencv-sift"``
            (``cv2.SIFT.compute`` on the same grid; slow reference, no contrast).
        device: torch device of the ``"torch"`` backend (default CPU).

    Returns:
        :class:`DenseSiftFeatures` with every frame of every size, sizes ascending.

    Raises:
        ShapeError: ``gray`` is not 2-D.
        ImageTooSmallError: the image is smaller than one descriptor footprint.

    Example:
        >>> import numpy as np
        >>> feats = dense_sift(np.random.default_rng(0).random((40, 48), dtype=np.float32))
        >>> feats.descriptors.shape[1], feats.descriptors.dtype.name
        (128, 'uint8')
    """
    if gray.ndim != 2:
        raise ShapeError("dense_sift input", gray.shape, "(H, W)", "convert the image to gray first")
    if gray.dtype == np.uint8:
        gray = gray.astype(np.float32) / np.float32(255.0)
    gray = np.ascontiguousarray(gray, dtype=np.float32)
    h, w = gray.shape
    check_footprint(h, w, config)
    grid = phow_grid(h, w, config)
    if backend == "torch":
        return _dsift_torch(gray, config, resolve_device(device))
    if backend == "opencv":
        compute = _dsift_one_scale
    elif backend == "opencv-sift":
        compute = _dsift_opencv_sift
    else:
        raise ConfigError(f"unknown dense SIFT backend {backend!r}; use one of {', '.join(map(repr, BACKENDS))}")
    parts = [compute(gray, size, off, ny, nx, config) for size, off, ny, nx in grid]
    sizes = np.concatenate([np.full(ny * nx, size, np.float32) for size, _, ny, nx in grid])
    return DenseSiftFeatures(
        keypoints=np.concatenate([p[0] for p in parts]),
        sizes=sizes,
        contrast=np.concatenate([p[1] for p in parts]),
        descriptors_by_bin=np.concatenate([p[2] for p in parts], axis=1),
    )


class DenseSIFT:
    """Callable wrapper of :func:`dense_sift` holding its configuration and backend.

    Example:
        >>> import numpy as np
        >>> extractor = DenseSIFT(DenseSiftConfig(sizes=(4,)))
        >>> len(extractor(np.zeros((32, 32), np.float32))) > 0
        True
    """

    def __init__(self, config: DenseSiftConfig = DenseSiftConfig(), backend: Backend = "torch",
                 device: str | None = None) -> None:
        if backend not in BACKENDS:
            raise ConfigError(f"unknown dense SIFT backend {backend!r}; use one of {', '.join(map(repr, BACKENDS))}")
        self.config = config
        self.backend: Backend = backend
        self.device = resolve_device(device)

    def __call__(self, gray: np.ndarray) -> DenseSiftFeatures:
        return dense_sift(gray, self.config, self.backend, self.device)

    def __repr__(self) -> str:
        return f"DenseSIFT(config={self.config!r}, backend={self.backend!r}, device={self.device!r})"
