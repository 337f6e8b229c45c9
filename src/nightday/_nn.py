"""Neutral building blocks shared by translate and discriminators.

Weight initialisation, strict config construction, checkpoint reading, and the autocast
context: nothing here imports a public nightday module, so both sides can use it.

Example:
    >>> import torch
    >>> from nightday._nn import init_weights
    >>> conv = torch.nn.Conv2d(1, 1, 3)
    >>> conv.apply(init_weights) is conv and float(conv.bias.detach().abs().sum()) == 0.0
    True
"""

from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path
from typing import Any, TypeVar

import torch
from torch import nn

from nightday.errors import CheckpointError, ConfigError

__all__ = ["init_weights", "strict_from_dict", "torch_load", "load_state_into", "autocast"]

T = TypeVar("T")


def init_weights(module: nn.Module) -> None:
    """The original ToDayGAN initialisation: conv weights ~ N(0, 0.02), biases zero."""
    if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
        nn.init.normal_(module.weight, 0.0, 0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)


def strict_from_dict(cls: type[T], data: dict[str, Any]) -> T:
    """Build the dataclass ``cls`` from ``data``, rejecting unknown keys with a clear error.

    Example:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class C:
        ...     a: int = 1
        >>> strict_from_dict(C, {"a": 2})
        C(a=2)
    """
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} fields {sorted(unknown)}; known: {sorted(names)}")
    return cls(**data)


def torch_load(path: Path) -> dict[str, torch.Tensor]:
    """A plain ``state_dict`` of tensors from a ``.pth`` file (no pickled code), or a CheckpointError."""
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for bad files
        raise CheckpointError(f"{path}: not a readable PyTorch state_dict ({type(exc).__name__}: {exc})") from exc
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: expected a plain state_dict of tensors")
    return state


def load_state_into(module: nn.Module, state: dict[str, torch.Tensor], path: Path, hint: str) -> None:
    """``module.load_state_dict(state)`` with errors that name the file, the layer and both shapes."""
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise CheckpointError(
            f"{path}: layers do not match the configured architecture "
            f"(missing {missing[:3]}{'...' if len(missing) > 3 else ''}, "
            f"unexpected {unexpected[:3]}{'...' if len(unexpected) > 3 else ''}). {hint}"
        )
    for key, tensor in state.items():
        if tuple(own[key].shape) != tuple(tensor.shape):
            raise CheckpointError(
                f"{path}: {key} has shape {tuple(tensor.shape)}, the configured architecture expects "
                f"{tuple(own[key].shape)}. {hint}"
            )
    module.load_state_dict(state)


def autocast(device: torch.device, precision: str) -> contextlib.AbstractContextManager[Any]:
    """Mixed precision for ``"bf16"`` / ``"fp16"`` (nothing for ``"fp32"``) on ``device``.

    Example:
        >>> import torch
        >>> with autocast(torch.device("cpu"), "fp32"):
        ...     pass
    """
    if precision == "fp32":
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    return torch.autocast(device_type=device.type, dtype=dtype)
