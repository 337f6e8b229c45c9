"""GAN losses of ToDayGAN: relativistic LSGAN with per-scale weights, and plain LSGAN."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from nightday.errors import ShapeError

__all__ = ["scale_weights", "relativistic_lsgan_loss", "lsgan_loss", "multiview_loss"]


def scale_weights(n: int) -> list[float]:
    """The original's weights of ``n`` scales: ``1, 2, ..., n`` with one added to the last.

    Example:
        >>> scale_weights(4)
        [1.0, 2.0, 3.0, 5.0]
    """
    weights = [float(i) for i in range(1, n + 1)]
    weights[-1] += 1.0
    return weights


def _weighted(losses: list[torch.Tensor]) -> torch.Tensor:
    weights = scale_weights(len(losses))
    return sum(w * loss for w, loss in zip(weights, losses)) / (sum(weights) * len(losses))  # type: ignore[return-value]


def relativistic_lsgan_loss(
    real: Sequence[torch.Tensor], fake: Sequence[torch.Tensor], for_discriminator: bool
) -> torch.Tensor:
    """Relativistic LSGAN over the scales of one branch (paper eq. 4, original weighting).

    Discriminator: ``mean((D(real) - D(fake) - 1)^2)``; generator:
    ``mean((D(real) - D(fake) + 1)^2)`` with the real predictions detached. Scales
    are weighted by :func:`scale_weights` and the sum divided by ``sum(w) * n``.

    Example:
        >>> import torch
        >>> r, f = [torch.ones(1, 2, 2)], [torch.zeros(1, 2, 2)]
        >>> float(relativistic_lsgan_loss(r, f, True)), float(relativistic_lsgan_loss(r, f, False))
        (0.0, 4.0)
    """
    if len(real) != len(fake):
        raise ShapeError("fake predictions", f"{len(fake)} scales", f"{len(real)} scales (as the real ones)",
                         "compute both with the same discriminator")
    y = -1.0 if for_discriminator else 1.0
    reals = list(real) if for_discriminator else [r.detach() for r in real]
    return _weighted([torch.mean((r - f + y) ** 2) for r, f in zip(reals, fake)])


def lsgan_loss(predictions: Sequence[torch.Tensor], target_real: bool) -> torch.Tensor:
    """Plain LSGAN (Mao et al.): ``mean((D(x) - t)^2)``, t = 1 for real, 0 for fake, scales weighted alike.

    Example:
        >>> import torch
        >>> float(lsgan_loss([torch.zeros(1, 2, 2)], target_real=True))
        1.0
    """
    target = 1.0 if target_real else 0.0
    return _weighted([torch.mean((p - target) ** 2) for p in predictions])


def multiview_loss(
    real: Sequence[Sequence[torch.Tensor]], fake: Sequence[Sequence[torch.Tensor]], for_discriminator: bool
) -> torch.Tensor:
    """Relativistic LSGAN averaged over the views of a :class:`MultiViewDiscriminator`.

    Example:
        >>> import torch
        >>> real = [[torch.ones(1, 2, 2)], [torch.ones(1, 1, 1)]]
        >>> fake = [[torch.zeros(1, 2, 2)], [torch.zeros(1, 1, 1)]]
        >>> float(multiview_loss(real, fake, for_discriminator=True))
        0.0
    """
    losses = [relativistic_lsgan_loss(r, f, for_discriminator) for r, f in zip(real, fake)]
    return sum(losses) / len(losses)  # type: ignore[return-value]
