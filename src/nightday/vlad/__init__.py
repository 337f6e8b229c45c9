"""DenseVLAD image descriptors (Torii et al., CVPR 2015), as the ToDayGAN paper used them.

The pipeline, each piece usable alone::

    image -> gray (MATLAB weights) -> DenseSIFT (VLFeat phow algorithm: torch or OpenCV)
          -> rootsift -> Vocabulary.assign -> vlad_aggregate (intra-normalised)
          -> PCAWhitening (optional) -> L2-normalised vector

Example:
    >>> from nightday.vlad import DenseVLAD
    >>> import numpy as np
    >>> DenseVLAD().encode(np.zeros((64, 64), np.uint8)).shape
    (16384,)
"""

from typing import Any

from nightday.vlad._dsift import DenseSIFT, DenseSiftConfig, DenseSiftFeatures, dense_sift, phow_grid
from nightday.vlad._pca import PCAWhitening
from nightday.vlad._pipeline import DenseVLAD, DenseVLADConfig
from nightday.vlad._vlad import VLADAggregator, intra_normalize, rootsift, rootsift_vlad_by_bin, vlad_aggregate
from nightday.vlad._vocabulary import Vocabulary

__all__ = [
    "DenseSIFT",
    "DenseSiftConfig",
    "DenseSiftFeatures",
    "DenseVLAD",
    "DenseVLADConfig",
    "DenseVLADModule",
    "PCAWhitening",
    "VLADAggregator",
    "Vocabulary",
    "dense_sift",
    "intra_normalize",
    "phow_grid",
    "rootsift",
    "rootsift_vlad_by_bin",
    "vlad_aggregate",
]


def __getattr__(name: str) -> Any:
    # DenseVLADModule is a torch.nn.Module: torch loads when it is first asked for.
    if name == "DenseVLADModule":
        from nightday.vlad._torch import DenseVLADModule

        globals()[name] = DenseVLADModule
        return DenseVLADModule
    raise AttributeError(f"module 'nightday.vlad' has no attribute {name!r}")
