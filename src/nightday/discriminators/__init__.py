"""ToDayGAN's discriminators: image views, multi-scale PatchGANs and relativistic LSGAN.

Usable on their own, e.g. as a retrieval-oriented adversarial loss in another GAN.

Example:
    >>> import torch
    >>> from nightday.discriminators import DiscriminatorConfig, MultiViewDiscriminator, multiview_loss
    >>> d = MultiViewDiscriminator(DiscriminatorConfig(ndf=4, n_layers=3))
    >>> real, fake = torch.rand(1, 3, 64, 64) * 2 - 1, torch.rand(1, 3, 64, 64) * 2 - 1
    >>> loss = multiview_loss(d(real), d(fake), for_discriminator=True)
    >>> loss.ndim
    0
"""

from nightday.discriminators._checkpoint import load_original_discriminator
from nightday.discriminators._losses import lsgan_loss, multiview_loss, relativistic_lsgan_loss, scale_weights
from nightday.discriminators._patchgan import (
    DISCRIMINATOR_PRESETS,
    DiscriminatorConfig,
    MultiScalePatchGAN,
    MultiViewDiscriminator,
    parse_views,
)
from nightday.discriminators._views import (
    ORIGINAL_BLUR_KERNEL,
    BlurredRGB,
    Concat,
    DenseRootSift,
    Gradients,
    Luminance,
    MagnitudeOrientation,
    luminance,
    make_view,
    original_blur_kernel,
)

__all__ = [
    "BlurredRGB",
    "Concat",
    "DISCRIMINATOR_PRESETS",
    "DenseRootSift",
    "DiscriminatorConfig",
    "Gradients",
    "Luminance",
    "MagnitudeOrientation",
    "MultiScalePatchGAN",
    "MultiViewDiscriminator",
    "ORIGINAL_BLUR_KERNEL",
    "load_original_discriminator",
    "lsgan_loss",
    "luminance",
    "make_view",
    "multiview_loss",
    "original_blur_kernel",
    "parse_views",
    "relativistic_lsgan_loss",
    "scale_weights",
]
