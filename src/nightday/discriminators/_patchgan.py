"""Multi-scale PatchGAN and ToDayGAN's multi-view discriminator."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from nightday._nn import init_weights, strict_from_dict
from nightday.discriminators._views import make_view, view_channels, view_letters
from nightday.errors import ConfigError

__all__ = ["MultiScalePatchGAN", "MultiViewDiscriminator", "DiscriminatorConfig", "DISCRIMINATOR_PRESETS",
           "parse_views"]


class MultiScalePatchGAN(nn.Module):
    """PatchGAN that emits a decision map after every downsampling layer.

    Layer 0: 4x4 stride-2 conv to ``ndf`` + PReLU. Layers 1..n-1: 4x4 stride-2 conv to
    ``ndf * mult + 1`` channels, instance norm, PReLU; the last channel is that scale's
    prediction and the others feed the next layer. Final layer: 4x4 stride-1 conv,
    norm, PReLU and a 4x4 conv to 1 channel. This is the original ToDayGAN layout, so
    its weights load unchanged. ``single_scale=True`` returns only the final decision
    (the vanilla CycleGAN PatchGAN's behaviour).

    Args:
        in_channels: channels of the view.
        ndf: base width.
        n_layers: downsampling layers (4 in ToDayGAN; the gradient branch uses 3).
        single_scale: only return the last layer's decision.

    Shape:
        ``(N, C, H, W) -> [ (N, h_i, w_i) ]``, coarser scales last.

    Example:
        >>> import torch
        >>> d = MultiScalePatchGAN(3, ndf=4, n_layers=3)
        >>> [tuple(p.shape) for p in d(torch.zeros(1, 3, 64, 64))]
        [(1, 17, 17), (1, 9, 9), (1, 11, 11)]
    """

    def __init__(self, in_channels: int, ndf: int = 64, n_layers: int = 4, single_scale: bool = False) -> None:
        super().__init__()
        if n_layers < 1:
            raise ConfigError(f"n_layers must be >= 1, got {n_layers}")
        self.single_scale = single_scale
        layers: list[nn.Sequential] = [nn.Sequential(nn.Conv2d(in_channels, ndf, 4, stride=2, padding=2), nn.PReLU())]
        mult = 1
        for n in range(1, n_layers):
            prev, mult = mult, min(2**n, 8)
            layers.append(nn.Sequential(
                nn.Conv2d(ndf * prev, ndf * mult + 1, 4, stride=2, padding=2),
                nn.InstanceNorm2d(ndf * mult + 1, affine=False), nn.PReLU(),
            ))
        prev, mult = mult, min(2**n_layers, 8)
        layers.append(nn.Sequential(
            nn.Conv2d(ndf * prev, ndf * mult, 4, stride=1, padding=2),
            nn.InstanceNorm2d(ndf * mult, affine=False), nn.PReLU(),
            nn.Conv2d(ndf * mult, 1, 4, stride=1, padding=2),
        ))
        self.layers = nn.ModuleList(layers)

    @property
    def num_scales(self) -> int:
        """Number of decision maps returned.

        Example:
            >>> MultiScalePatchGAN(3, ndf=4, n_layers=4).num_scales
            4
            >>> MultiScalePatchGAN(3, ndf=4, single_scale=True).num_scales
            1
        """
        return 1 if self.single_scale else len(self.layers) - 1

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        predictions: list[torch.Tensor] = []
        last = len(self.layers) - 1
        x = self.layers[0](x)
        for i in range(1, last + 1):
            out = self.layers[i](x)
            if i == last:
                predictions.append(out[:, -1])
            else:
                if not self.single_scale:
                    predictions.append(out[:, -1])
                x = out[:, :-1]
        return predictions


def parse_views(spec: str | list[str]) -> list[str]:
    """Split a view specification like the paper's ("C,L,G", "C+L+G", ["C", "G"]).

    Example:
        >>> parse_views("C,L,G"), parse_views("C+L+G")
        (['C', 'L', 'G'], ['C+L+G'])
    """
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    views = [i.strip().upper().replace(" ", "") for i in items if i.strip()]
    if not views:
        raise ConfigError(f"no discriminator views in {spec!r}")
    for view in views:
        view_letters(view)
    return views


@dataclass(frozen=True)
class DiscriminatorConfig:
    """Architecture of :class:`MultiViewDiscriminator`.

    Args:
        views: one branch per view, e.g. ``"C,L,G"`` (ToDayGAN), ``"C"`` (CycleGAN-like).
        ndf: base width.
        n_layers: downsampling layers; gradient-based branches (``G``, ``M``) use one
            fewer, as the original (their input is already subsampled).
        single_scale: only the final decision per branch (vanilla PatchGAN).
        blur_kernel: ``"original"`` or ``"gaussian"`` for the ``C`` view.

    Example:
        >>> DiscriminatorConfig().views
        'C,L,G'
    """

    views: str = "C,L,G"
    ndf: int = 64
    n_layers: int = 4
    single_scale: bool = False
    blur_kernel: str = "original"

    def to_json(self) -> str:
        """JSON of the fields.

        Example:
            >>> import json
            >>> json.loads(DiscriminatorConfig(views="L,G").to_json())["views"]
            'L,G'
        """
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DiscriminatorConfig:
        """Build from a dict, rejecting unknown keys.

        Example:
            >>> DiscriminatorConfig.from_dict({"views": "L,G", "ndf": 16}) == DiscriminatorConfig(views="L,G", ndf=16)
            True
        """
        return strict_from_dict(cls, data)


#: The rows of the paper's Table 1 (discriminator variants).
DISCRIMINATOR_PRESETS: dict[str, DiscriminatorConfig] = {
    "cyclegan": DiscriminatorConfig(views="C", single_scale=True, blur_kernel="original"),
    "C": DiscriminatorConfig(views="C"),
    "C,G": DiscriminatorConfig(views="C,G"),
    "L,G": DiscriminatorConfig(views="L,G"),
    "C,L": DiscriminatorConfig(views="C,L"),
    "C+L+G": DiscriminatorConfig(views="C+L+G"),
    "C,L,M": DiscriminatorConfig(views="C,L,M"),
    "C,L,G": DiscriminatorConfig(views="C,L,G"),
    "todaygan": DiscriminatorConfig(views="C,L,G"),
}

_ORIGINAL_BRANCH_NAMES = {"C": "rgb", "L": "gray", "G": "grad"}


def _branch_name(view: str) -> str:
    return _ORIGINAL_BRANCH_NAMES.get(view, view.lower().replace("+", "_"))


class MultiViewDiscriminator(nn.Module):
    """One multi-scale PatchGAN per view of the image ("clones" in the paper).

    Args:
        config: views and architecture (default: ToDayGAN's ``C,L,G``).

    Returns (forward):
        A list (one entry per view, in config order) of lists of decision maps.

    Example:
        >>> import torch
        >>> d = MultiViewDiscriminator(DiscriminatorConfig(ndf=4, n_layers=3))
        >>> out = d(torch.zeros(1, 3, 64, 64))
        >>> len(out), [len(o) for o in out]
        (3, [3, 3, 2])
    """

    def __init__(self, config: DiscriminatorConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else DiscriminatorConfig()
        self.view_names = parse_views(self.config.views)
        self.views = nn.ModuleDict()
        self.branches = nn.ModuleDict()
        for view in self.view_names:
            name = _branch_name(view)
            module = make_view(view, self.config.blur_kernel)
            channels = view_channels(module)
            gradient_based = any(letter in ("G", "M", "S") for letter in view.split("+")) and "+" not in view
            layers = self.config.n_layers - 1 if gradient_based else self.config.n_layers
            self.views[name] = module
            self.branches[name] = MultiScalePatchGAN(channels, self.config.ndf, max(1, layers),
                                                     single_scale=self.config.single_scale)
        self.apply(init_weights)

    def forward(self, x: torch.Tensor) -> list[list[torch.Tensor]]:
        return [self.branches[name](self.views[name](x)) for name in self.branches]
