"""DenseVLAD as torch operations: batched, on any device, and differentiable.

The same algorithm as the ``"opencv"`` backend (VLFeat 0.9.21's flat-window dense
SIFT, RootSIFT, hard-assigned intra-normalised VLAD), written so that

* a batch of same-size gray images goes through in one pass, on CPU or GPU;
* the descriptors never exist as one ``(N, 128)`` matrix: each block of grid rows is
  gathered, normalised, quantised, RootSIFT-ed, assigned and summed while it is in
  cache (a 640x480 image has 278,766 descriptors, 35.7 M values; full passes over
  them were what made the numpy pipeline slow);
* with ``quantize="ste"`` or ``"none"`` every step is differentiable with respect to
  the pixels (the argmin of the hard assignment aside), which is what
  :class:`DenseVLADModule` exposes;
* on the CPU without autograd, the four scales run on a pool of one-thread workers
  (as many as torch's thread count): whole scales keep the cores busy where torch's
  intra-op threads on 4096-descriptor blocks did not (1.95x vs 1.65x on 2 cores), and
  OpenCV does three steps it is faster at (the pre-smoothing, the very ``sepFilter2D``
  of the ``"opencv"`` backend, and two transposes).

kornia's filters are not used for the three filters here because none reproduces
VLFeat's arithmetic: phow's pre-smoothing is scipy's ``gaussian_filter`` with
*symmetric* (half-sample) reflection, which kornia's ``"reflect"`` (reflect-101) is
not; VLFeat's gradient is a central difference with one-sided differences on the
border, where kornia's ``spatial_gradient(mode="diff")`` replicates the edge (half
the value); and the triangular pooling is evaluated only at the descriptor grid
(stride 2), which kornia's ``filter2d`` cannot do.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Literal, NamedTuple, TypeVar, cast

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nightday.errors import ConfigError, ShapeError
from nightday.vlad._dsift import DenseSiftConfig, _gaussian_kernel, _window_mean, check_footprint, phow_grid
from nightday.vlad._dsift import _presmooth as _presmooth_cv2
from nightday.vlad._pca import PCAWhitening
from nightday.vlad._pipeline import DenseVLAD, DenseVLADConfig
from nightday.vlad._vocabulary import Vocabulary

__all__ = ["Quantize", "rgb_to_gray_torch", "dense_sift_torch", "dense_vlad_torch", "check_gray_batch",
           "DenseVLADModule"]

Quantize = Literal["floor", "ste", "none"]

_NUM_ORIENTATIONS = 8
_NUM_SPATIAL = 4
_GRAY_WEIGHTS = (0.2989, 0.5870, 0.1140)
_EPS_F32 = float(torch.finfo(torch.float32).eps)
#: Descriptors gathered and reduced at a time: 4096 x 128 floats = 2 MiB, inside L2 + L3 here.
_BLOCK_DESCRIPTORS = 4096
_DEFAULT_SIFT = DenseSiftConfig()
_HALF = (torch.float16, torch.bfloat16)
_Fn = TypeVar("_Fn", bound=Callable[..., Any])


def _full_precision(x: Tensor) -> tuple[Tensor, contextlib.AbstractContextManager[Any]]:
    """``x`` upcast to float32 if it is half precision, and a context with autocast off on its device.

    DenseVLAD's arithmetic is the reference's in float32. Inside a mixed-precision region
    (``TrainConfig(amp=True)``) a generator's output is bf16/fp16 and the einsum and
    matmuls here would run in it too: the uint8 gray levels, RootSIFT's 1e-12 and the
    normalisations would be lost, and the numpy fast paths reject the dtype.
    """
    return (x.float() if x.dtype in _HALF else x), torch.autocast(device_type=x.device.type, enabled=False)


def _float32(fn: _Fn) -> _Fn:
    """Run ``fn(x, ...)`` on :func:`_full_precision`'s ``x`` and inside its context."""

    @functools.wraps(fn)
    def wrapper(x: Any, *args: Any, **kwargs: Any) -> Any:
        if not isinstance(x, Tensor):
            return fn(x, *args, **kwargs)
        x, full_precision = _full_precision(x)
        with full_precision:
            return fn(x, *args, **kwargs)

    return cast(_Fn, wrapper)


@_float32
def rgb_to_gray_torch(rgb: Tensor, round_to_uint8: Quantize = "floor") -> Tensor:
    """MATLAB ``rgb2gray`` weights on a ``(B, 3, H, W)`` tensor in [0, 1] -> ``(B, H, W)``.

    Args:
        rgb: float RGB in [0, 1].
        round_to_uint8: ``"floor"`` rounds to the 256 levels the reference's ``uint8``
            gray has (no gradient); ``"ste"`` does the same forward with a
            straight-through gradient; ``"none"`` keeps the continuous value.

    Example:
        >>> import torch
        >>> rgb_to_gray_torch(torch.full((1, 3, 2, 2), 200 / 255)).mul(255).round()[0, 0, 0].item()
        200.0
    """
    if rgb.ndim != 4 or rgb.shape[1] != 3:
        raise ShapeError("RGB batch", tuple(rgb.shape), "(B, 3, H, W)")
    w = torch.tensor(_GRAY_WEIGHTS, dtype=rgb.dtype, device=rgb.device)
    gray = torch.einsum("bchw,c->bhw", rgb, w)
    if round_to_uint8 == "none":
        return gray
    levels = (gray * 255.0).round().clamp(0.0, 255.0) / 255.0
    if round_to_uint8 == "ste":
        return gray + (levels - gray).detach()
    return levels


def check_gray_batch(gray: Tensor, config: DenseSiftConfig, what: str = "gray batch") -> None:
    """Raise a :class:`~nightday.errors.NightdayError` unless ``gray`` is a usable ``(B, H, W)`` float batch.

    Example:
        >>> import torch
        >>> check_gray_batch(torch.zeros(1, 40, 40), DenseSiftConfig())
    """
    if not isinstance(gray, Tensor):
        raise ShapeError(what, type(gray).__name__, "a torch.Tensor (B, H, W)")
    if gray.ndim != 3:
        raise ShapeError(what, tuple(gray.shape), "(B, H, W)", "stack same-size gray images into one batch")
    if not gray.is_floating_point():
        raise ConfigError(f"{what}: expected a float tensor in [0, 1], got dtype {gray.dtype}")
    check_footprint(gray.shape[-2], gray.shape[-1], config, f"{what}: each image")


def _reflect_indices(n: int, radius: int, device: torch.device) -> Tensor:
    # scipy.ndimage "reflect" (d c b a | a b c d | d c b a), valid for any radius.
    i = torch.arange(-radius, n + radius, device=device) % (2 * n)
    return torch.where(i >= n, 2 * n - 1 - i, i)


def _presmooth(gray: Tensor, config: DenseSiftConfig, scales: Sequence[int] | None = None) -> Tensor:
    """``(B, H, W)`` -> ``(B, S, H, W)``: per scale, scipy ``gaussian_filter(sigma=size / magnification)``.

    All scales (or the ``scales`` given, by index). On the CPU without autograd, OpenCV's
    ``sepFilter2D`` of the ``"opencv"`` backend filters each; otherwise they go through one
    convolution (kernels zero-padded to the longest of all scales, so one scale alone gets
    the same values).
    """
    chosen = range(len(config.sizes)) if scales is None else scales
    if gray.device.type == "cpu" and gray.dtype == torch.float32 and not (torch.is_grad_enabled() and gray.requires_grad):
        # The "opencv" backend's filter (same kernel, same symmetric border): the same
        # values to float rounding, 20x faster than a one-channel torch convolution here.
        return torch.from_numpy(np.stack([np.stack([_presmooth_cv2(g, config.sizes[i], config) for i in chosen])
                                          for g in gray.numpy()]))
    kernels = [_gaussian_kernel(size / config.magnification) for size in config.sizes]
    radius = max((len(k) - 1) // 2 for k in kernels)
    bank = torch.zeros((len(chosen), 2 * radius + 1), dtype=gray.dtype)
    for i, scale in enumerate(chosen):
        k = kernels[scale]
        r = (len(k) - 1) // 2
        bank[i, radius - r : radius + r + 1] = torch.from_numpy(k).to(gray.dtype)
    bank = bank.to(gray.device)
    b, h, w = gray.shape
    x = gray.index_select(1, _reflect_indices(h, radius, gray.device))
    x = x.index_select(2, _reflect_indices(w, radius, gray.device)).unsqueeze(1)
    x = F.conv2d(x, bank.view(-1, 1, 2 * radius + 1, 1))
    return F.conv2d(x, bank.view(-1, 1, 1, 2 * radius + 1), groups=len(chosen))


def _gradients(image: Tensor) -> tuple[Tensor, Tensor]:
    """VLFeat's central differences, one-sided on the border, of a ``(B, H, W)`` image.

    The image is extended linearly by one pixel (``2 x0 - x1``), so one central
    difference over the extension gives the border's one-sided difference.
    """
    x = torch.cat([2 * image[:, :, :1] - image[:, :, 1:2], image, 2 * image[:, :, -1:] - image[:, :, -2:-1]], 2)
    x = torch.cat([2 * x[:, :1] - x[:, 1:2], x, 2 * x[:, -1:] - x[:, -2:-1]], 1)
    gx = 0.5 * (x[:, 1:-1, 2:] - x[:, 1:-1, :-2])
    gy = 0.5 * (x[:, 2:, 1:-1] - x[:, :-2, 1:-1])
    return gx, gy


def _padded_gradients(image: Tensor, pad: tuple[int, int, int, int]) -> tuple[Tensor, Tensor]:
    """:func:`_gradients` border-replicated by ``pad`` (``(left, right, top, bottom)``), without autograd.

    The same values as ``F.pad(_gradients(image), pad, mode="replicate")``, bit for bit
    (the same operations on the same operands), written straight into the padded planes
    instead of through two concatenated copies of the image and two padded copies of
    the gradients.
    """
    left, right, top, bottom = pad
    b, h, w = image.shape
    out = []
    for axis in (2, 1):  # gx along W, gy along H
        g = torch.empty((b, h + top + bottom, w + left + right), dtype=image.dtype, device=image.device)
        inner = g[:, top : top + h, left : left + w]
        n = image.shape[axis]
        torch.sub(image.narrow(axis, 2, n - 2), image.narrow(axis, 0, n - 2), out=inner.narrow(axis, 1, n - 2))
        first, second = image.narrow(axis, 0, 1), image.narrow(axis, 1, 1)
        last, before = image.narrow(axis, n - 1, 1), image.narrow(axis, n - 2, 1)
        inner.narrow(axis, 0, 1).copy_(second - (2 * first - second))  # the linear extension's differences
        inner.narrow(axis, n - 1, 1).copy_((2 * last - before) - before)
        inner.mul_(0.5)
        g[:, top : top + h, :left] = inner[:, :, :1]
        g[:, top : top + h, left + w :] = inner[:, :, -1:]
        g[:, :top] = g[:, top : top + 1]
        g[:, top + h :] = g[:, top + h - 1 : top + h]
        out.append(g)
    return out[0], out[1]


def _fast_atan2(y: Tensor, x: Tensor) -> Tensor:
    # VLFeat vl_fast_atan2_f (a rational approximation): the reference's orientations come from it.
    abs_y = y.abs() + _EPS_F32
    signed_y = torch.where(x >= 0, abs_y, -abs_y)
    r = (x - signed_y) / (x.abs() + abs_y)
    angle = torch.where(x >= 0, math.pi / 4, 3 * math.pi / 4) + (0.1821 * r * r - 0.9675) * r
    return torch.where(y < 0, -angle, angle)


def _orientation_maps(image: Tensor, pad: tuple[int, int, int, int], workspace: _Workspace | None = None) -> Tensor:
    """Gradient magnitude split between the two nearest of 8 orientations, border-replicated by ``pad``.

    ``pad`` is ``(left, right, top, bottom)``. Returns ``(B, 8, H', W')`` in
    channels-last memory (the layout the pooling convolution is fastest on).
    Replicating gradients before binning equals replicating the maps, which is
    VLFeat's padding of the pooling. Without autograd the same arithmetic runs in
    place (:func:`_orientation_maps_inplace`, bit-identical).
    """
    if not (torch.is_grad_enabled() and image.requires_grad):
        gx, gy = _padded_gradients(image, pad)
        return _orientation_maps_inplace(gx, gy, workspace)
    gx, gy = _gradients(image)
    if any(pad):
        both = F.pad(torch.stack([gx, gy], 1), pad, mode="replicate")
        gx, gy = both[:, 0], both[:, 1]
    angle = _fast_atan2(gy, gx)
    # VLFeat's vl_fast_sqrt_f returns 0 below 1e-8; this also keeps sqrt's infinite
    # derivative at 0 out of the backward pass.
    squared = gx * gx + gy * gy
    magnitude = torch.where(squared >= 1e-8, squared.clamp_min(1e-8).sqrt(), torch.zeros_like(squared))
    nt = angle * (_NUM_ORIENTATIONS / (2 * math.pi))
    nt = torch.where(nt < 0, nt + _NUM_ORIENTATIONS, nt)  # VLFeat's vl_mod_2pi_f, in bin units
    lower = torch.floor(nt)
    high = ((nt - lower) * magnitude).unsqueeze(-1)
    lower = torch.where(lower >= _NUM_ORIENTATIONS, lower - _NUM_ORIENTATIONS, lower)  # nt rounded up to 8
    upper = torch.where(lower >= _NUM_ORIENTATIONS - 1, 0.0, lower + 1.0)
    maps = torch.zeros((*angle.shape, _NUM_ORIENTATIONS), dtype=image.dtype, device=image.device)
    maps = maps.scatter(-1, lower.to(torch.int64).unsqueeze(-1), magnitude.unsqueeze(-1) - high)
    maps = maps.scatter_add(-1, upper.to(torch.int64).unsqueeze(-1), high)
    return maps.permute(0, 3, 1, 2)


def _orientation_maps_inplace(gx: Tensor, gy: Tensor, workspace: _Workspace | None = None) -> Tensor:
    """:func:`_orientation_maps` from the padded gradients, without autograd: the same values, in place.

    ``torch.where`` with scalar branches takes a slow CPU path (about 5x an arithmetic
    pass), and every out-of-place step allocates a full-resolution plane, so the
    selections are written as exact arithmetic instead: multiplying by +-1 negates
    exactly, ``pi / 2 -+ pi / 4`` rounds to the same float32 constants, adding 0 or 8
    keeps every other bit, and the wrap of bin 8 to 0 is an integer mask.
    """
    dtype = gx.dtype
    one = torch.ones((), dtype=dtype, device=gx.device)
    # +1 where VLFeat takes x >= 0, else -1: adding +0.0 turns -0.0 into +0.0 and changes
    # nothing else, so copysign gives exactly that (a bool mask -> float is 4x slower).
    sign_x = gx + 0.0
    torch.copysign(one, sign_x, out=sign_x)
    abs_y = gy.abs().add_(_EPS_F32)
    r = torch.addcmul(gx, abs_y, sign_x, value=-1.0).div_(gx.abs().add_(abs_y))
    angle = r.mul(0.1821).mul_(r).sub_(0.9675).mul_(r).add_(sign_x.mul_(-math.pi / 4).add_(math.pi / 2))
    y_sign = gy + 0.0
    angle.mul_(torch.copysign(one, y_sign, out=y_sign))  # -1 where y < 0, else +1
    squared = gx * gx
    squared.add_(gy * gy)
    below = squared < 1e-8
    magnitude = squared.sqrt_().masked_fill_(below, 0.0)
    nt = angle.mul_(_NUM_ORIENTATIONS / (2 * math.pi))
    nt.add_((nt < 0).view(torch.uint8).to(dtype).mul_(float(_NUM_ORIENTATIONS)))  # via uint8: 4x faster than bool
    lower = torch.floor(nt)
    high = nt.sub_(lower).mul_(magnitude).unsqueeze(-1)
    lower_index = lower.to(torch.int64).bitwise_and_(_NUM_ORIENTATIONS - 1).unsqueeze(-1)
    # (in float: torch's int64 add with a scalar is 8x slower than the float add and conversion)
    upper_index = lower.add_(1.0).to(torch.int64).bitwise_and_(_NUM_ORIENTATIONS - 1).unsqueeze(-1)
    shape = (*gx.shape, _NUM_ORIENTATIONS)
    maps = workspace.get("maps", shape, gx).zero_() if workspace is not None else torch.zeros(
        shape, dtype=dtype, device=gx.device)
    maps.scatter_(-1, lower_index, magnitude.unsqueeze(-1).sub_(high)).scatter_add_(-1, upper_index, high)
    return maps.permute(0, 3, 1, 2)


def _pooled_grid(image: Tensor, size: int, stride: int, phase: int, workspace: _Workspace | None = None) -> Tensor:
    """Triangular pooling of the orientation maps of ``(B, H, W)``, at pixels ``phase + stride * i``.

    Returns ``(B, 8, Hs, Ws)``, contiguous: along a grid row, the pooled values of one
    orientation are adjacent, which is what the descriptor gather reads (16 runs of a
    whole row per descriptor row).
    """
    maps = _orientation_maps(image, (size - 1 - phase, size - 1, size - 1 - phase, size - 1), workspace)
    taps = torch.arange(-size + 1, size, dtype=maps.dtype, device=maps.device)
    triangle = ((size - taps.abs()) / float(size * size)).repeat(_NUM_ORIENTATIONS, 1)
    x = F.conv2d(maps, triangle.view(_NUM_ORIENTATIONS, 1, -1, 1), stride=(stride, 1), groups=_NUM_ORIENTATIONS)
    x = F.conv2d(x, triangle.view(_NUM_ORIENTATIONS, 1, 1, -1), stride=(1, stride), groups=_NUM_ORIENTATIONS)
    nhwc = x.permute(0, 2, 3, 1)
    if x.device.type == "cpu" and x.dtype == torch.float32 and not x.requires_grad and nhwc.is_contiguous():
        # The convolution leaves it channels-last; OpenCV's transpose is 3x faster than torch's copy.
        b, o, hs, ws = x.shape
        out = torch.empty((b, o, hs, ws), dtype=x.dtype)
        for source, target in zip(nhwc, out):
            cv2.transpose(source.reshape(hs * ws, o).numpy(), target.view(o, hs * ws).numpy())
        return out
    return x.contiguous()


def _cell_view(pooled: Tensor, size: int, off: int, ny: int, nx: int, step: int, stride: int) -> Tensor:
    """A ``(B, 4, 4, 8, ny, nx)`` strided view: per spatial bin ``[by, bx]`` and orientation, all frames.

    Flattening axes 1-3 gives VLFeat's descriptor layout ``o + 8 * (bx + 4 * by)``,
    the last two VLFeat's frame order. No data is copied.
    """
    b, o, hs, ws = pooled.shape
    bin_step, frame_step = size // stride, step // stride
    start = (off // stride) * (ws + 1)
    return pooled.as_strided(
        (b, _NUM_SPATIAL, _NUM_SPATIAL, o, ny, nx),
        (o * hs * ws, bin_step * ws, bin_step, hs * ws, frame_step * ws, frame_step),
        pooled.storage_offset() + start,
    )


class _FrameTerms(NamedTuple):
    """Per frame of one scale, what its block needs besides the bins (each ``(B, n, 1)``)."""

    contrast: Tensor  #: the window-weighted mean of the bins
    limit: Tensor  #: 0.2 x the L2 norm of the bins (VLFeat's clamp, before its first normalisation)
    gain: Tensor  #: 512, or 0 for a frame below the contrast threshold (VLFeat zeroes those)


def _frame_terms(pooled: Tensor, window: Tensor, size: int, off: int, ny: int, nx: int, step: int,
                 stride: int, threshold: float) -> _FrameTerms:
    """Per frame of one scale, from the sum and the sum of squares of its 128 window-weighted bins.

    ``pooled`` is ``_pooled_grid``'s ``(B, 8, Hs, Ws)``; ``window`` the ``(4,)`` Gaussian
    window weight of a bin row or column (bin ``[by, bx]`` weighs ``window[by] * window[bx]``).
    Both sums are one strided, dilated 4x4 filter of the orientation-summed grid, 16 times
    fewer values than the descriptors, so the blocks need no pass of their own for the
    contrast and the first L2 norm; the rest is computed here once per scale rather than
    once per block. Frames are in VLFeat's order.
    """
    b = pooled.shape[0]
    both = torch.stack([pooled.sum(1), pooled.square().sum(1)], 1)  # (B, 2, Hs, Ws)
    taps = torch.stack([window, window.square()], -1).view(_NUM_SPATIAL, 1, 2, 1, 1)  # [bin, sum / squares]
    # The filter is separable (the squares' too: (w_y w_x)^2 = w_y^2 w_x^2): 4 strided row taps,
    # then 4 column taps, as strided views summed in place (torch's dilated convolution takes a
    # slow path here: 2.7 ms a scale, the 16 taps of the 4x4 filter 1.9 ms, these 8 taps less).
    hs, ws = both.shape[-2:]
    bin_step, frame_step = size // stride, step // stride
    first = off // stride
    rows = None
    for by in range(_NUM_SPATIAL):
        tap = both.as_strided((b, 2, ny, ws), (2 * hs * ws, hs * ws, frame_step * ws, 1),
                              both.storage_offset() + (first + by * bin_step) * ws)
        rows = tap * taps[by] if rows is None else torch.addcmul(rows, tap, taps[by])
    assert rows is not None
    sums = None
    for bx in range(_NUM_SPATIAL):
        tap = rows[..., first + bx * bin_step :: frame_step][..., :nx]
        sums = tap * taps[bx] if sums is None else torch.addcmul(sums, tap, taps[bx])
    assert sums is not None
    weighted_sum, squared_sum = sums[:, 0].reshape(b, -1, 1), sums[:, 1].reshape(b, -1, 1)
    contrast = weighted_sum / float((3 * size + 1) ** 2)
    # sqrt'(0) is infinite, and flat regions give all-zero frames: their limit gets a zero gradient.
    limit = 0.2 * torch.where(squared_sum > 0, squared_sum.clamp_min(1e-30).sqrt(), torch.zeros_like(squared_sum))
    gain = (~(contrast < threshold)).to(contrast.dtype).mul_(512.0)
    return _FrameTerms(contrast, limit, gain)


class _Workspace:
    """Buffers reused from block to block (without autograd, when the consumer is done with
    a block before asking for the next): a fresh 2 MiB tensor per block costs page faults
    in a worker thread, whose malloc arena gives the pages back. One per thread
    (:func:`_thread_workspace`): about 6 MiB for the blocks (their size does not grow with
    the batch) and up to :attr:`KEEP_BYTES` for one image's orientation maps; a larger
    request gets a tensor of its own.
    """

    KEEP_BYTES = 16 << 20
    #: Views kept for reuse (block shapes repeat: a few per image size and scale).
    KEEP_VIEWS = 64

    def __init__(self) -> None:
        self._buffers: dict[str, Tensor] = {}
        self._views: dict[tuple[Any, ...], Tensor] = {}

    def get(self, name: str, shape: tuple[int, ...], like: Tensor) -> Tensor:
        """An uninitialised ``shape`` tensor of ``like``'s dtype and device, the same memory each time.

        The same tensor object, too, for a shape asked before: slicing and viewing the
        buffer anew cost 19 us a call, 4 ms of Python an encode (220 calls).
        """
        key = (name, tuple(shape), like.dtype, like.device)
        view = self._views.get(key)
        if view is not None:
            return view
        n = math.prod(shape)
        if n * like.element_size() > self.KEEP_BYTES:
            return torch.empty(shape, dtype=like.dtype, device=like.device)
        buffer = self._buffers.get(name)
        if buffer is None or buffer.numel() < n or buffer.dtype != like.dtype or buffer.device != like.device:
            buffer = self._buffers[name] = torch.empty(n, dtype=like.dtype, device=like.device)
            self._views = {k: v for k, v in self._views.items() if k[0] != name}  # views of the old buffer
        if len(self._views) >= self.KEEP_VIEWS:
            self._views.clear()
        view = self._views[key] = buffer[:n].view(shape)
        return view


_THREAD_STATE = threading.local()


def _thread_workspace() -> _Workspace:
    """This thread's :class:`_Workspace`."""
    workspace = getattr(_THREAD_STATE, "workspace", None)
    if workspace is None:
        workspace = _THREAD_STATE.workspace = _Workspace()
    return workspace


def _descriptor_rows(columns: Tensor, workspace: _Workspace | None = None) -> Tensor:
    """``(B, 128, n)`` -> ``(B, n, 128)``, contiguous: one descriptor a row.

    On the CPU without autograd OpenCV's blocked transpose does it (twice as fast as
    torch's strided copy, which walks one operand 4 bytes at a time).
    """
    if columns.device.type == "cpu" and columns.dtype == torch.float32 and not columns.requires_grad:
        shape = (columns.shape[0], columns.shape[2], columns.shape[1])
        rows = workspace.get("rows", shape, columns) if workspace is not None else torch.empty(shape, dtype=columns.dtype)
        for source, target in zip(columns, rows):
            cv2.transpose(source.numpy(), target.numpy())
        return rows
    return columns.transpose(1, 2).contiguous()


def _normalize_quantize(raw: Tensor, limit: Tensor, gain: Tensor, quantize: Quantize) -> Tensor:
    """VLFeat's L2 / clamp 0.2 / L2, ``min(512 x, 255)``, truncation, contrast zeroing on ``(..., 128)`` rows.

    ``limit`` and ``gain`` are each row's :class:`_FrameTerms`. ``min(x / n1, 0.2) /
    n2`` is computed as ``min(x, 0.2 n1) / ||min(x, 0.2 n1)||``: the same value up to
    float rounding, in fewer passes over the block. Works in place unless gradients are
    needed.
    """
    if not (torch.is_grad_enabled() and raw.requires_grad):
        x = torch.minimum(raw, limit, out=raw)
        scale = torch.linalg.vector_norm(x, dim=-1, keepdim=True).add_(_EPS_F32)
        x.mul_(torch.div(gain, scale, out=scale)).clamp_(max=255.0)
        return x if quantize == "none" else x.floor_()  # "ste" without autograd is the floor
    x = torch.minimum(raw, limit)
    x = (x * (gain / (torch.linalg.vector_norm(x, dim=-1, keepdim=True) + _EPS_F32))).clamp(max=255.0)
    if quantize == "floor":
        return x.floor()
    if quantize == "ste":
        return x + (x.floor() - x).detach()
    return x


def _rootsift(x: Tensor) -> Tensor:
    """``sqrt(x / (sum x + 1e-12))`` on ``(..., D)`` rows, as ``sqrt(x) / sqrt(sum x + 1e-12)``."""
    if not (torch.is_grad_enabled() and x.requires_grad):
        inv = x.sum(-1, keepdim=True).add_(1e-12).rsqrt_()
        if x.device.type == "cpu" and x.is_contiguous():
            # torch's CPU sqrt takes a slow path on zeros (10x slower on RootSIFT's many
            # zero bins); numpy's does not. Same values, in place on the same memory.
            np.sqrt(x.numpy(), out=x.numpy())
            return x.mul_(inv)
        return x.sqrt_().mul_(inv)
    inv = (x.sum(-1, keepdim=True) + 1e-12).rsqrt()
    # sqrt'(0) is infinite and zero entries are common: give them a zero gradient.
    return torch.where(x > 0, x.clamp_min(1e-30).sqrt(), torch.zeros_like(x)) * inv


def _assign(x: Tensor, centers_t: Tensor, sq_norms: Tensor, out: Tensor | None = None) -> Tensor:
    """Nearest centre (squared L2) of each row of ``x`` ``(n, D)``.

    The score is :meth:`~nightday.vlad.Vocabulary.assign`'s, ``||c||^2 - 2 x.c`` in the
    dtype of ``x``, and ties go to the first centre, as there. On the CPU numpy's
    ``argmin`` takes it (5x faster than torch's over 128 columns). All-zero rows (low
    contrast: VLFeat zeroes them, and RootSIFT keeps exact zeros) score exactly
    ``||c||^2`` on every centre (``||c||^2 + (-2) * 0``), so they go to the first centre of
    smallest ``||c||^2`` with no mask of their own (test). ``out`` is an ``(n, K)`` buffer
    for the scores.
    """
    return _nearest(torch.addmm(sq_norms, x, centers_t, alpha=-2.0, out=out))


def _nearest(scores: Tensor) -> Tensor:
    """Column of the smallest score in each row, ties to the first (numpy's argmin on the CPU)."""
    if scores.device.type == "cpu":
        return torch.from_numpy(scores.numpy().argmin(1))
    return scores.argmin(1)


def _descriptor_blocks(
    gray: Tensor, config: DenseSiftConfig, quantize: Quantize, block: int
) -> Iterator[tuple[Tensor, Tensor]]:
    """Yield ``(descriptors (B, n, 128), contrast (B, n, 1))`` blocks in VLFeat's frame order.

    Frames whose contrast is below ``config.contrast_threshold`` have all-zero descriptors.

    Scale by scale (sizes ascending), each scale's grid rows top to bottom, about
    ``block`` descriptors at a time.
    """
    smoothed = _presmooth(gray, config)  # (B, S, H, W)
    for scale, geometry in enumerate(phow_grid(gray.shape[1], gray.shape[2], config)):
        yield from _scale_blocks(smoothed[:, scale], geometry, config, quantize, block)


def _scale_blocks(
    smoothed: Tensor, geometry: tuple[int, int, int, int], config: DenseSiftConfig, quantize: Quantize, block: int,
    workspace: _Workspace | None = None,
) -> Iterator[tuple[Tensor, Tensor]]:
    """:func:`_descriptor_blocks` of one scale: ``smoothed`` ``(B, H, W)``, ``geometry`` its
    ``(size, offset, ny, nx)`` from :func:`~nightday.vlad._dsift.phow_grid`.

    With a ``workspace`` every block is written into the same memory: the caller must be
    done with a block before it takes the next."""
    size, off, ny, nx = geometry
    b = smoothed.shape[0]
    grad = torch.is_grad_enabled() and smoothed.requires_grad
    stride = math.gcd(config.step, size)  # every bin centre of this scale lies on this sub-grid
    pooled = _pooled_grid(smoothed, size, stride, off % stride, workspace)
    window = torch.tensor([_window_mean(size, i, config.window_size) * size for i in range(_NUM_SPATIAL)],
                          dtype=smoothed.dtype, device=smoothed.device)
    cells = _cell_view(pooled, size, off, ny, nx, config.step, stride)
    terms = _frame_terms(pooled, window, size, off, ny, nx, config.step, stride, config.contrast_threshold)
    weights = (window[:, None] * window[None, :]).view(_NUM_SPATIAL, _NUM_SPATIAL, 1, 1, 1)  # [by, bx]
    # Grid rows per block: the count nearest to `block` descriptors (a batch of eight 640 px
    # images has 2,472 descriptors a grid row: one row a block was 9 % slower than two).
    rows = max(1, round(block / (nx * b)))
    for j in range(0, ny, rows):
        part = cells[:, :, :, :, j : j + rows]
        frames = slice(j * nx, min(ny, j + rows) * nx)
        if grad:
            columns = (part * weights).reshape(b, 128, -1)
        else:  # write the product straight into a contiguous block (mul keeps the view's strides)
            columns = workspace.get("columns", part.shape, smoothed) if workspace is not None else torch.empty(
                part.shape, dtype=smoothed.dtype, device=smoothed.device)
            torch.mul(part, weights, out=columns)
            columns = columns.view(b, 128, -1)
        raw = _descriptor_rows(columns, workspace)
        yield (_normalize_quantize(raw, terms.limit[:, frames], terms.gain[:, frames], quantize),
               terms.contrast[:, frames])


@_float32
def dense_sift_torch(
    gray: Tensor, config: DenseSiftConfig = _DEFAULT_SIFT, quantize: Quantize = "floor",
    block: int = _BLOCK_DESCRIPTORS,
) -> tuple[Tensor, Tensor]:
    """Dense SIFT of a ``(B, H, W)`` float gray batch in [0, 1], as VLFeat's ``vl_phow``.

    Args:
        gray: same-size gray images (float32 for the reference arithmetic; float64 works).
        config: grid, scales and thresholds (the reference's by default).
        quantize: ``"floor"`` gives the reference's integer levels (0-255 as floats);
            ``"ste"`` the same values with a straight-through gradient; ``"none"``
            skips the truncation (continuous values).
        block: descriptors processed at a time.

    Returns:
        ``descriptors`` ``(B, N, 128)`` in VLFeat's frame order and layout
        ``o + 8 * (bx + 4 * by)``, and ``contrast`` ``(B, N)``.

    Raises:
        ShapeError, ConfigError, ImageTooSmallError: the batch is not a usable
            ``(B, H, W)`` float tensor.

    Example:
        >>> import torch
        >>> d, c = dense_sift_torch(torch.rand(2, 40, 48))
        >>> d.shape[0], d.shape[2], bool((d == d.floor()).all())
        (2, 128, True)
    """
    check_gray_batch(gray, config)
    parts = list(_descriptor_blocks(gray, config, quantize, block))
    return torch.cat([p[0] for p in parts], dim=1), torch.cat([p[1].squeeze(-1) for p in parts], dim=1)


@_float32
def dense_vlad_torch(
    gray: Tensor, centers: Tensor, center_sq_norms: Tensor | None = None,
    config: DenseSiftConfig = _DEFAULT_SIFT, quantize: Quantize = "floor", block: int = _BLOCK_DESCRIPTORS,
    soft_assignment: float = 0.0,
) -> Tensor:
    """DenseVLAD of a gray batch: dense SIFT, RootSIFT, hard assignment, intra-normalised VLAD.

    Args:
        gray: ``(B, H, W)`` float gray images in [0, 1].
        centers: ``(K, 128)`` vocabulary on the same device.
        center_sq_norms: ``(K,)`` squared centre norms used for the assignment (pass
            :class:`~nightday.vlad.Vocabulary`'s, summed as the reference summed them,
            to decide ties such as all-zero descriptors the same way); computed if omitted.
        config: dense SIFT parameters.
        quantize: see :func:`dense_sift_torch`.
        block: descriptors processed at a time (larger is better on a GPU).
        soft_assignment: 0 (default): the assignment passes no gradient. ``alpha > 0``:
            the values stay the hard assignment's, but the gradient is that of the soft
            assignment ``softmax(-alpha * ||x - c||^2)`` (straight-through), so it also
            moves descriptors between centres. Only changes anything under autograd.

    Returns:
        ``(B, K * 128)`` unit-norm VLAD vectors (centre-major), differentiable with
        respect to ``gray`` unless ``quantize="floor"``.

    Example:
        >>> import torch
        >>> from nightday.vlad import Vocabulary
        >>> voc = torch.from_numpy(Vocabulary.torii15().centers)
        >>> v = dense_vlad_torch(torch.rand(2, 40, 40), voc)
        >>> v.shape, [round(float(n), 4) for n in v.norm(dim=1)]
        (torch.Size([2, 16384]), [1.0, 1.0])
    """
    if centers.ndim != 2 or centers.shape[1] != 128:
        raise ShapeError("vocabulary centres", tuple(centers.shape), "(K, 128)")
    check_gray_batch(gray, config)
    b = gray.shape[0]
    k, d = centers.shape
    centers = centers.to(gray.dtype)
    sq = (centers * centers).sum(1) if center_sq_norms is None else center_sq_norms.to(gray.dtype)
    _check_soft_assignment(soft_assignment)
    assignment = _Assignment(centers.t().contiguous(), sq, b, soft_assignment)
    if torch.is_grad_enabled() and gray.requires_grad:
        sums, counts = assignment.accumulate(_descriptor_blocks(gray, config, quantize, block))
    else:
        # Scale by scale, each scale's sums its own, added in scale order: the same arithmetic
        # whether the scales run here or on the pool of `workers` threads (`threads` torch
        # threads each), so a vector does not depend on the thread count. The per-block
        # operations are too small for torch's intra-op threads to keep two cores busy
        # (1.65x); whole scales are not (1.95x).
        grid = phow_grid(gray.shape[1], gray.shape[2], config)

        def scale_sums(scale: int) -> tuple[Tensor, Tensor]:
            smoothed = _presmooth(gray, config, [scale])[:, 0]
            workspace = _thread_workspace()
            return assignment.accumulate(_scale_blocks(smoothed, grid[scale], config, quantize, block, workspace),
                                         workspace)

        workers, threads = _scale_workers(gray, len(grid))
        scales = range(len(grid))
        parts = list(_thread_pool(workers, threads).map(scale_sums, scales) if workers > 1 else map(scale_sums, scales))
        sums, counts = parts[0]
        for more_sums, more_counts in parts[1:]:
            sums, counts = sums.add_(more_sums), counts.add_(more_counts)
    residuals = (sums - counts[:, None].to(gray.dtype) * centers.repeat(b, 1)).view(b, k, d)
    return _intra_normalize(residuals)


def _check_soft_assignment(value: float) -> float:
    if value < 0:
        raise ConfigError(f"soft_assignment must be >= 0 (0: off), got {value}")
    return float(value)


class _Assignment:
    """Hard assignment and VLAD sums of descriptor blocks (RootSIFT applied here).

    With ``soft > 0`` and descriptors that need a gradient, the sums and counts keep the
    hard assignment's values but take the gradient of the soft assignment
    ``softmax(-soft * ||x - c||^2)`` over the centres (straight-through): the gradient then
    also says which centre a descriptor should move towards, which the argmin cannot.
    """

    def __init__(self, centers_t: Tensor, sq_norms: Tensor, batch: int, soft: float = 0.0) -> None:
        self.centers_t, self.sq_norms, self.batch, self.soft = centers_t, sq_norms, batch, soft

    def accumulate(self, blocks: Iterator[tuple[Tensor, Tensor]],
                   workspace: _Workspace | None = None) -> tuple[Tensor, Tensor]:
        """``(B * K, 128)`` sums of the blocks' RootSIFT rows per centre, and ``(B * K,)`` counts."""
        d, k = self.centers_t.shape
        b, device, dtype = self.batch, self.centers_t.device, self.centers_t.dtype
        base = (torch.arange(b, device=device) * k).view(b, 1)
        sums = torch.zeros((b * k, d), dtype=dtype, device=device)
        soft_sums: list[Tensor] = []
        soft_counts: list[Tensor] = []
        indices: list[Tensor] = []
        for descriptors, _ in blocks:
            x = _rootsift(descriptors).reshape(-1, d)
            # The soft path needs the assignment's scores with their gradient: the hard index
            # is their argmin, the same scores _assign computes.
            scores = (torch.addmm(self.sq_norms, x, self.centers_t, alpha=-2.0)
                      if self.soft > 0 and x.requires_grad else None)
            with torch.no_grad():
                if scores is not None:
                    index = _nearest(scores.detach())
                else:
                    out = workspace.get("distances", (len(x), k), x) if workspace is not None else None
                    index = _assign(x.detach(), self.centers_t, self.sq_norms, out)
                if b > 1:
                    index = (index.view(b, -1) + base).view(-1)
            if scores is not None:
                sums = sums.index_add(0, index, x.detach())
                # ||x||^2 is the same for every centre of a row: the softmax needs only the scores.
                weights = torch.softmax(scores.mul(-self.soft), dim=1).view(b, -1, k)
                soft_sums.append(torch.bmm(weights.transpose(1, 2), x.view(b, -1, d)))
                soft_counts.append(weights.sum(1))
            else:
                sums = sums.index_add(0, index, x) if x.requires_grad else sums.index_add_(0, index, x)
            indices.append(index)
        counts = torch.bincount(torch.cat(indices), minlength=b * k) if indices else torch.zeros(
            b * k, dtype=torch.int64, device=device)
        if not soft_sums:
            return sums, counts
        soft_sum = torch.stack(soft_sums).sum(0).view(b * k, d)
        soft_count = torch.stack(soft_counts).sum(0).view(b * k)
        return sums + (soft_sum - soft_sum.detach()), counts.to(dtype) + (soft_count - soft_count.detach())


def _scale_workers(gray: Tensor, scales: int) -> tuple[int, int]:
    """``(workers, torch threads each)`` to run the scales on.

    On the CPU without autograd, torch's thread count split between up to one worker per
    scale (2 threads: 2 workers of 1; 16: 4 of 4); otherwise ``(1, 1)``: the calling thread
    (on a GPU the device does the parallel work).
    """
    if gray.device.type != "cpu" or (torch.is_grad_enabled() and gray.requires_grad):
        return 1, 1
    total = max(1, torch.get_num_threads())
    workers = min(total, scales)
    return workers, max(1, total // workers)


_POOLS: dict[tuple[int, int], ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()


def _thread_pool(workers: int, threads: int = 1) -> ThreadPoolExecutor:
    """A lasting pool of ``workers`` threads, each running torch with ``threads`` intra-op threads.

    ``torch.set_num_threads`` is per thread for the OpenMP and MKL pools, but it also sets
    the count that a thread takes at its first parallel operation; each pool thread settles
    its count first, then the caller's count is set back. A forked child starts with no
    pools (their threads do not survive the fork).
    """
    with _POOLS_LOCK:
        pool = _POOLS.get((workers, threads))
        if pool is None:
            caller = torch.get_num_threads()
            started = threading.Barrier(workers + 1)

            def init() -> None:
                torch.set_num_threads(threads)
                torch.get_num_threads()  # settles this thread's count before the caller's is set back
                started.wait()

            pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="nightday-vlad", initializer=init)
            for _ in range(workers):
                pool.submit(lambda: None)
            started.wait()
            torch.set_num_threads(caller)
            _POOLS[(workers, threads)] = pool
        return pool


def _forget_pools() -> None:
    global _POOLS_LOCK
    _POOLS.clear()
    _POOLS_LOCK = threading.Lock()


os.register_at_fork(after_in_child=_forget_pools)


def _safe_l2(x: Tensor, dim: int | tuple[int, ...]) -> Tensor:
    """``x / ||x||`` along ``dim``, zero where the norm is zero (and a zero gradient there)."""
    norm = torch.linalg.vector_norm(x, dim=dim, keepdim=True)
    return torch.where(norm > 0, x / norm.clamp_min(1e-30), torch.zeros_like(x))


def _intra_normalize(residuals: Tensor) -> Tensor:
    """``(B, K, D)`` residual sums -> ``(B, K * D)``: each centre L2-normalised, then the whole vector."""
    return _safe_l2(_safe_l2(residuals, -1).flatten(1), 1)


class DenseVLADModule(nn.Module):
    """DenseVLAD as a differentiable ``torch.nn.Module``: ``(B, 3, H, W)`` RGB in [0, 1] -> ``(B, D)``.

    Built like :class:`~nightday.vlad.DenseVLAD` (same config, vocabulary and optional
    PCA-whitening) and computing the same pipeline, so it can serve as a retrieval loss
    on the device of the network that produced the images. Gradients reach the pixels
    through the gray conversion, the pre-smoothing, gradients, orientation binning,
    pooling, normalisation and RootSIFT, and through the VLAD residuals; the hard
    assignment's argmin passes none, unless ``soft_assignment`` lends it a soft one.

    Args:
        config: the pipeline configuration (``max_side`` is applied with torch's
            antialiased bicubic resize, close to but not equal to PIL's).
        vocabulary: the visual vocabulary (default: the shipped Torii K=128 one).
        pca: an optional fitted :class:`~nightday.vlad.PCAWhitening`.
        quantize: the descriptors' ``uint8`` truncation: ``"ste"`` (default: the
            reference's values forward, straight-through gradient; cosine 0.9999999 to
            :class:`~nightday.vlad.DenseVLAD` on the Tokyo pair), ``"none"`` (skipped:
            smoother, but RootSIFT then sees the small entries the truncation zeroes:
            cosine 0.992-0.993) or ``"floor"`` (reference values, no gradient through
            the descriptors).
        gray_levels: the rounding of gray to 256 levels, same choices (``"none"``:
            cosine 0.9998-0.9999 to the reference).
        soft_assignment: the sharpness ``alpha`` of the soft assignment whose gradient
            replaces the hard assignment's missing one (0, the default: none; see
            :func:`dense_vlad_torch`). The vectors are unchanged.

    Shape:
        - Input: ``(B, 3, H, W)``, float, values in [0, 1], ``H, W >=`` the dense SIFT footprint.
        - Output: ``(B, D)``, unit L2 norm; ``D = K * 128`` or the PCA dimension.

    Raises:
        ShapeError, ConfigError, ImageTooSmallError: input of the wrong shape, dtype or size.

    Example:
        >>> import torch
        >>> module = DenseVLADModule()
        >>> image = torch.rand(1, 3, 48, 48, requires_grad=True)
        >>> v = module(image)
        >>> v.shape, bool(torch.autograd.grad(v.sum(), image)[0].abs().sum() > 0)
        (torch.Size([1, 16384]), True)
    """

    centers: Tensor
    center_sq_norms: Tensor

    def __init__(self, config: DenseVLADConfig | None = None, vocabulary: Vocabulary | None = None,
                 pca: PCAWhitening | None = None, quantize: Quantize = "ste", gray_levels: Quantize = "ste",
                 soft_assignment: float = 0.0) -> None:
        super().__init__()
        self.soft_assignment = _check_soft_assignment(soft_assignment)
        for name, value in (("quantize", quantize), ("gray_levels", gray_levels)):
            if value not in ("ste", "none", "floor"):
                raise ConfigError(f"{name} must be 'ste', 'none' or 'floor', got {value!r}")
        self.config = config if config is not None else DenseVLADConfig()
        vocabulary = vocabulary if vocabulary is not None else Vocabulary.torii15()
        if vocabulary.dim != 128:
            raise ShapeError("vocabulary centres", vocabulary.centers.shape, "(K, 128)", "DenseVLAD needs RootSIFT centres")
        self.quantize: Quantize = quantize
        self.gray_levels: Quantize = gray_levels
        self.register_buffer("centers", torch.from_numpy(vocabulary.centers.copy()))
        self.register_buffer("center_sq_norms", torch.from_numpy(vocabulary._sq_norms.copy()))
        self.pca_center = bool(pca.center) if pca is not None and pca.fitted else False
        if pca is not None and pca.fitted:
            assert pca.components is not None and pca.mean is not None
            if pca.input_dim != vocabulary.num_centers * vocabulary.dim:
                raise ShapeError("PCA input", pca.input_dim, vocabulary.num_centers * vocabulary.dim,
                                 "fit the PCA on VLADs of this vocabulary")
            self.register_buffer("pca_components", torch.from_numpy(pca.components.copy()))
            self.register_buffer("pca_mean", torch.from_numpy(pca.mean.copy()))
        else:
            self.pca_components: Tensor | None = None
            self.pca_mean: Tensor | None = None

    @classmethod
    def from_dense_vlad(cls, encoder: DenseVLAD, **kwargs: Any) -> DenseVLADModule:
        """The module computing what ``encoder`` computes (its config, vocabulary and PCA).

        Example:
            >>> from nightday.vlad import DenseVLAD
            >>> DenseVLADModule.from_dense_vlad(DenseVLAD()).out_dim
            16384
        """
        return cls(encoder.config, encoder.vocabulary, encoder.pca, **kwargs)

    @property
    def out_dim(self) -> int:
        """Output dimension.

        Example:
            >>> from nightday.vlad import DenseVLAD
            >>> DenseVLADModule.from_dense_vlad(DenseVLAD()).out_dim  # without PCA, K * 128
            16384
        """
        if self.pca_components is not None:
            return int(self.pca_components.shape[0])
        return int(self.centers.numel())

    def forward(self, rgb: Tensor) -> Tensor:
        if not isinstance(rgb, Tensor):
            raise ShapeError("DenseVLADModule input", type(rgb).__name__, "a (B, 3, H, W) float tensor in [0, 1]")
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ShapeError("DenseVLADModule input", tuple(rgb.shape), "(B, 3, H, W)",
                             "pass RGB images in [0, 1], channels first")
        if not rgb.is_floating_point():
            raise ConfigError(f"DenseVLADModule input: expected a float tensor in [0, 1], got dtype {rgb.dtype}; "
                              "divide uint8 images by 255")
        rgb, full_precision = _full_precision(rgb)
        with full_precision:
            return self._encode(rgb)

    def _encode(self, rgb: Tensor) -> Tensor:
        max_side = self.config.max_side
        h, w = rgb.shape[-2:]
        if max_side is not None and max(h, w) > max_side:
            scale = max_side / max(h, w)
            size = (max(1, round(h * scale)), max(1, round(w * scale)))
            rgb = F.interpolate(rgb, size=size, mode="bicubic", antialias=True, align_corners=False).clamp(0.0, 1.0)
        gray = rgb_to_gray_torch(rgb, self.gray_levels)
        vlad = dense_vlad_torch(gray, self.centers, self.center_sq_norms, self.config.sift, self.quantize,
                                soft_assignment=self.soft_assignment)
        if self.pca_components is None:
            return vlad
        assert self.pca_mean is not None
        if self.pca_center:
            vlad = vlad - self.pca_mean
        return _safe_l2(vlad @ self.pca_components.t(), 1)
