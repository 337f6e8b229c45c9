"""Loading discriminators written by the original ToDayGAN code."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import torch
from torch import nn

from nightday._nn import load_state_into, torch_load
from nightday.discriminators._patchgan import DiscriminatorConfig, MultiViewDiscriminator
from nightday.errors import CheckpointError

__all__ = ["load_original_discriminator"]


def load_original_discriminator(path: str | os.PathLike[str], config: Any = None) -> nn.Module:
    """Load one ``{epoch}_net_D{i}.pth`` of the original code into a MultiViewDiscriminator.

    The original branches ``model_rgb``, ``model_gray``, ``model_grad`` are the views
    ``C``, ``L``, ``G``. With ``config=None``, ``ndf`` and ``n_layers`` are inferred.

    Example:
        >>> import tempfile, pathlib, torch
        >>> d = MultiViewDiscriminator(DiscriminatorConfig(ndf=4, n_layers=3))
        >>> original = {k.replace("branches.", "model_").replace(".layers.", "."): v for k, v in d.state_dict().items()}
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "150_net_D0.pth"
        >>> torch.save(original, path)
        >>> load_original_discriminator(path).config.ndf
        4
    """
    path = Path(path)
    state = torch_load(path)
    renamed: dict[str, torch.Tensor] = {}
    for key, tensor in state.items():
        match = re.match(r"^model_(\w+?)\.(\d+)\.(.*)$", key)
        if not match:
            raise CheckpointError(f"{path}: unexpected key {key!r}; not an original ToDayGAN discriminator")
        renamed[f"branches.{match[1]}.layers.{match[2]}.{match[3]}"] = tensor
    if config is None:
        ndf = int(state["model_rgb.0.0.weight"].shape[0]) if "model_rgb.0.0.weight" in state else 64
        n_layers = len({k.split(".")[1] for k in state if k.startswith("model_rgb.")}) - 1
        config = DiscriminatorConfig(views="C,L,G", ndf=ndf, n_layers=max(1, n_layers))
    disc = MultiViewDiscriminator(config)
    load_state_into(disc, renamed, path, f"Configured as {config}; check ndf and n_layers.")
    return disc
