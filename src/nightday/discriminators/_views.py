"""The inputs ToDayGAN's discriminators look at, as differentiable torch/kornia modules.

Each view maps an RGB batch in [-1, 1] (NCHW) to the tensor one discriminator
branch sees. The paper's letters: ``C`` blurred colour, ``L`` luminance,
``G`` x/y gradients of the 2x-subsampled luminance, ``M`` gradient magnitude and
orientation. ``S`` is nightday's own: DenseVLAD's dense RootSIFT descriptors as a
feature map, so a discriminator judges exactly what the retrieval descriptor reads.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from nightday.errors import ConfigError, ShapeError

__all__ = [
    "ORIGINAL_BLUR_KERNEL",
    "original_blur_kernel",
    "luminance",
    "BlurredRGB",
    "Luminance",
    "Gradients",
    "MagnitudeOrientation",
    "DenseRootSift",
    "Concat",
    "make_view",
    "VIEW_CHANNELS",
    "view_letters",
]

#: scipy ``gaussian_filter(delta_5x5, sigma=3)`` in reflect mode: what the original code
#: builds and calls a "5x5 Gaussian with sigma 3". Nearly uniform (0.0399 .. 0.0401).
ORIGINAL_BLUR_KERNEL = np.array(
    [
        [0.03989173, 0.0399667, 0.04001229, 0.0399667, 0.03989173],
        [0.0399667, 0.0400418, 0.04008748, 0.0400418, 0.0399667],
        [0.04001229, 0.04008748, 0.0401332, 0.04008748, 0.04001229],
        [0.0399667, 0.0400418, 0.04008748, 0.0400418, 0.0399667],
        [0.03989173, 0.0399667, 0.04001229, 0.0399667, 0.03989173],
    ],
    dtype=np.float64,
)


def original_blur_kernel() -> np.ndarray:
    """The original ToDayGAN blur kernel, recomputed exactly as scipy does it.

    ``gaussian_filter`` in reflect mode with truncate 4 applies the 1-D kernel of
    radius 12 with half-sample symmetric boundary folding; on a centred 5x5 delta the
    result is separable, so this folds the 1-D kernel once per axis.

    Example:
        >>> k = original_blur_kernel()
        >>> bool(np.allclose(k, ORIGINAL_BLUR_KERNEL, atol=1e-8))
        True
    """
    sigma, size = 3.0, 5
    radius = int(4.0 * sigma + 0.5)
    taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    taps /= taps.sum()
    one_d = np.zeros(size)
    centre = size // 2
    for offset, weight in zip(range(-radius, radius + 1), taps):
        pos = centre + offset
        # Half-sample symmetric reflection: ... 1 0 | 0 1 2 3 4 | 4 3 ...
        period = 2 * size
        pos %= period
        if pos >= size:
            pos = period - 1 - pos
        one_d[pos] += weight
    return np.outer(one_d, one_d)


def luminance(x: torch.Tensor) -> torch.Tensor:
    """``0.299 R + 0.587 G + 0.114 B`` as a 1-channel tensor (on [-1, 1] inputs, like the original).

    Example:
        >>> import torch
        >>> luminance(torch.ones(1, 3, 2, 2)).shape
        torch.Size([1, 1, 2, 2])
    """
    if x.ndim != 4 or x.shape[1] != 3:
        raise ShapeError("luminance input", tuple(x.shape), "(N, 3, H, W)")
    return 0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3]


class BlurredRGB(nn.Module):
    """Blurred colour view ``C``: depthwise 5x5 blur with zero padding 2 (as the original).

    Args:
        kernel: ``"original"`` (the near-uniform kernel the original code uses,
            the default so checkpoints and losses match) or ``"gaussian"`` (a true
            5x5 Gaussian with sigma 3 via kornia).

    Example:
        >>> import torch
        >>> BlurredRGB()(torch.zeros(2, 3, 8, 8)).shape
        torch.Size([2, 3, 8, 8])
    """

    channels = 3
    weight: torch.Tensor

    def __init__(self, kernel: str = "original") -> None:
        super().__init__()
        if kernel == "original":
            k = torch.tensor(ORIGINAL_BLUR_KERNEL, dtype=torch.float32)
        elif kernel == "gaussian":
            import kornia

            k = kornia.filters.get_gaussian_kernel2d((5, 5), (3.0, 3.0))[0].float()
        else:
            raise ConfigError(f"blur kernel must be 'original' or 'gaussian', got {kernel!r}")
        self.kernel_name = kernel
        self.register_buffer("weight", k[None].clone(), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        import kornia

        return kornia.filters.filter2d(x, self.weight.to(dtype=x.dtype), border_type="constant")


class Luminance(nn.Module):
    """Luminance view ``L``.

    Example:
        >>> import torch
        >>> Luminance()(torch.ones(1, 3, 4, 4)).shape
        torch.Size([1, 1, 4, 4])
    """

    channels = 1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return luminance(x)


def _gray_gradients(x: torch.Tensor) -> torch.Tensor:
    # Subsample by 2 with stride, then [-1 0 1] along x and y, valid convolution.
    gray = luminance(x)[:, :, ::2, ::2]
    import kornia

    # kornia's unnormalised "diff" kernels are [-1, 0, 1] in x and y with replicate
    # padding; dropping the border gives the original's valid convolution exactly.
    grads = kornia.filters.spatial_gradient(gray, mode="diff", order=1, normalized=False)
    return grads[:, 0, :, 1:-1, 1:-1]


class Gradients(nn.Module):
    """Gradient view ``G``: x and y differences of the 2x-subsampled luminance.

    Output has 2 channels and ``(H/2 - 2, W/2 - 2)`` pixels (valid 3x3 convolution,
    as in the original).

    Example:
        >>> import torch
        >>> Gradients()(torch.zeros(1, 3, 16, 20)).shape
        torch.Size([1, 2, 6, 8])
    """

    channels = 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _gray_gradients(x)


class MagnitudeOrientation(nn.Module):
    """The paper's ``M`` view: gradient magnitude and orientation (radians / pi).

    Example:
        >>> import torch
        >>> MagnitudeOrientation()(torch.zeros(1, 3, 16, 20)).shape
        torch.Size([1, 2, 6, 8])
    """

    channels = 2

    def __init__(self, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        g = _gray_gradients(x)
        dx, dy = g[:, 0:1], g[:, 1:2]
        magnitude = torch.sqrt(dx * dx + dy * dy + self.eps)
        orientation = torch.atan2(dy, dx + self.eps) / torch.pi
        return torch.cat([magnitude, orientation], dim=1)


class DenseRootSift(nn.Module):
    """The ``S`` view: DenseVLAD's dense RootSIFT descriptors, as a ``128 * len(sizes)``-channel map.

    The gray image (MATLAB weights, continuous) goes through the differentiable dense
    SIFT of :mod:`nightday.vlad` (VLFeat's PHOW grid, step 2, bins 4, 6, 8, 10 by
    default, no quantisation), then RootSIFT. All scales share their frame centres, so
    each scale's grid is cropped to the coarsest one's and the scales are stacked as
    channels: one position of the map is one place of the image described at every bin
    size, what the VLAD encoder assigns to its vocabulary. Like ``G`` the map is at
    half resolution (one position per grid step of 2 px), so its branch has one
    downsampling layer fewer.

    Args:
        sizes: bin sizes in pixels (DenseVLAD's by default).

    Raises:
        ImageTooSmallError: (in forward) an image too small for the coarsest grid.

    Example:
        >>> import torch
        >>> view = DenseRootSift(sizes=(4, 6))
        >>> view.channels, tuple(view(torch.zeros(1, 3, 64, 64)).shape)
        (256, (1, 256, 23, 23))
    """

    def __init__(self, sizes: tuple[int, ...] = (4, 6, 8, 10)) -> None:
        super().__init__()
        from nightday.vlad import DenseSiftConfig

        self.sift = DenseSiftConfig(sizes=tuple(sizes))
        self.channels = 128 * len(self.sift.sizes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        from nightday.vlad._dsift import phow_grid
        from nightday.vlad._torch import _rootsift, dense_sift_torch, rgb_to_gray_torch

        if x.ndim != 4 or x.shape[1] != 3:
            raise ShapeError("dense RootSIFT view input", tuple(x.shape), "(N, 3, H, W)")
        gray = rgb_to_gray_torch(((x.float() + 1) * 0.5).clamp(0, 1), "none")
        descriptors = _rootsift(dense_sift_torch(gray, self.sift, quantize="none")[0])  # (B, sum ny*nx, 128)
        grid = phow_grid(gray.shape[1], gray.shape[2], self.sift)
        ny, nx = min(g[2] for g in grid), min(g[3] for g in grid)
        maps, start = [], 0
        for _, _, rows, cols in grid:
            scale = descriptors[:, start:start + rows * cols].reshape(x.shape[0], rows, cols, 128)
            maps.append(scale[:, :ny, :nx].permute(0, 3, 1, 2))
            start += rows * cols
        return torch.cat(maps, dim=1).to(x.dtype)


def view_channels(view: nn.Module) -> int:
    """Channels a view module outputs (its ``channels`` attribute)."""
    return int(view.__dict__.get("channels", type(view).__dict__.get("channels", 0)))


class Concat(nn.Module):
    """Channel concatenation of views of the same size (the paper's ``C+L+G``).

    Views of smaller size (the gradients) are resized to the first view's size.

    Example:
        >>> import torch
        >>> Concat([BlurredRGB(), Luminance()])(torch.zeros(1, 3, 8, 8)).shape
        torch.Size([1, 4, 8, 8])
    """

    def __init__(self, views: list[nn.Module]) -> None:
        super().__init__()
        self.views = nn.ModuleList(views)
        self.channels = sum(view_channels(v) for v in views)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outs = [v(x) for v in self.views]
        size = outs[0].shape[-2:]
        outs = [o if o.shape[-2:] == size else F.interpolate(o, size=size, mode="bilinear", align_corners=False)
                for o in outs]
        return torch.cat(outs, dim=1)


_VIEWS = {"C": BlurredRGB, "L": Luminance, "G": Gradients, "M": MagnitudeOrientation, "S": DenseRootSift}
VIEW_CHANNELS = {"C": 3, "L": 1, "G": 2, "M": 2, "S": 512}


def view_letters(spec: str) -> list[str]:
    """The letters of one view (``"C+L"`` -> ``["C", "L"]``), each checked.

    Raises:
        ConfigError: a letter that is not a view.

    Example:
        >>> view_letters("c+g")
        ['C', 'G']
    """
    letters = [s.strip().upper() for s in spec.split("+")]
    for letter in letters:
        if letter not in _VIEWS:
            raise ConfigError(f"unknown view {letter!r} in {spec!r}; "
                              "use C, L, G, M, S or a '+' of them, e.g. 'C,L,G' or 'C+L+G'")
    return letters


def make_view(spec: str, blur_kernel: str = "original") -> nn.Module:
    """Build a view from a letter (``C``, ``L``, ``G``, ``M``, ``S``) or a ``+`` concatenation.

    Example:
        >>> make_view("C+L+G").channels
        6
    """
    letters = view_letters(spec)
    modules = [BlurredRGB(blur_kernel) if letter == "C" else _VIEWS[letter]() for letter in letters]
    return modules[0] if len(modules) == 1 else Concat(modules)
