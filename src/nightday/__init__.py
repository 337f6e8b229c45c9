"""nightday: night-to-day image translation (ToDayGAN) for retrieval-based localization.

Public modules, loaded on first use so ``import nightday`` stays light:

- :mod:`nightday.vlad` -- DenseVLAD image descriptors (dense RootSIFT, VLAD, PCA-whitening).
- :mod:`nightday.translate` -- the ToDayGAN/ComboGAN generator, inference and training.
- :mod:`nightday.discriminators` -- ToDayGAN's multi-view, multi-scale discriminators and losses.
- :mod:`nightday.retrieve` -- poses, the faiss reference index, localization and evaluation.

Example:
    >>> import nightday
    >>> isinstance(nightday.__version__, str)
    True
"""

from __future__ import annotations

import importlib
import logging
from typing import Any

__version__ = "0.1.0"

__all__ = ["__version__", "discriminators", "errors", "io", "retrieve", "translate", "vlad"]

_SUBMODULES = {"vlad", "translate", "discriminators", "retrieve", "errors", "io"}

logging.getLogger(__name__).addHandler(logging.NullHandler())


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        module = importlib.import_module(f"nightday.{name}")
        globals()[name] = module
        return module
    raise AttributeError(f"module 'nightday' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
