"""A synthetic night camera: day images degraded the way a night camera degrades them.

Night frames are grey, brightened by a long exposure and high gain, and covered in sensor
noise that is *spatially correlated* (demosaicing and the camera's own denoising spread it
over neighbouring pixels; on Gardens Point's night camera adjacent pixels of the noise
correlate at about 0.6-0.85) and then JPEG-compressed. A day image passed through that
model gives a pixel-aligned (noisy, clean) pair, as many as there are day crops, which is
what a learned denoiser needs and what unpaired day/night data never provides.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from nightday._nn import strict_from_dict
from nightday._preprocess import Denoise
from nightday.errors import ConfigError

__all__ = ["NightCamera"]

#: ITU-R BT.601 luma weights, as DenseVLAD's gray conversion uses them.
_LUMA = (0.2989, 0.5870, 0.1140)


def _check_range(name: str, lo: float, hi: float, low: float, high: float) -> None:
    if not low <= lo <= hi <= high:
        raise ConfigError(f"NightCamera.{name} must be (lo, hi) with {low} <= lo <= hi <= {high}, got ({lo}, {hi})")


@dataclass(frozen=True)
class NightCamera:
    """Parameters of the synthetic night degradation (each drawn uniformly per image).

    The clean target is the day image in gray with a brightening gamma ``g`` drawn from
    ``gamma`` (``255 * (I / 255) ** g``; the same curve on input and target, so the pair
    differs only by the camera's noise and compression, not by a tone the network would
    have to guess). The input adds noise of standard deviation ``noise`` levels (of 255) at
    mid-grey, shaped by ``2 * sqrt(I (1 - I))`` so it vanishes in black and in saturated
    white as a clipped sensor's does; the white noise is blurred by a Gaussian of sigma
    ``correlation`` pixels (then rescaled to its standard deviation), which gives adjacent
    pixels a correlation of ``exp(-1 / (4 sigma^2))``; the result is rounded to 8 bits and
    JPEG-encoded at a quality drawn from ``jpeg_quality`` (OpenCV). Last, the translator's
    classical pre-step ``denoise`` and ``clip_highlights`` (if any) is applied to the input, because the generator
    only ever sees night images after it: set it to the translator's ``denoise``.

    ``exposure_median`` models a night camera's auto-exposure, which the gamma above leaves
    out: Gardens Point's night frames all have a median near 128 of 255 (day frames of the same
    places: 26-146). When it is set, the *input* (not the target) is re-toned by the gamma
    that puts its median at a value drawn from that range, before the noise, so the pair also
    teaches the generator to give a normalised exposure back its day tone.

    Args:
        gamma: range of the brightening gamma (1: none).
        noise: range of the noise standard deviation at mid-grey, in 8-bit levels.
        correlation: range of the noise blur sigma in pixels (0: white noise).
        jpeg_quality: range of the JPEG quality (100 and 100: still encoded, nearly lossless).
        exposure_median: range of the input's median after the auto-exposure, in ``(0, 1)``
            (None: no auto-exposure, the input has the target's tone).
        denoise, denoise_strength, clip_highlights: the translator's pre-step (see
            :func:`nightday.retrieve.denoise` and :func:`nightday.retrieve.clip_highlights`),
            applied to the degraded input.

    Example:
        >>> import torch
        >>> day = torch.rand(2, 3, 32, 32) * 2 - 1
        >>> noisy, clean = NightCamera().degrade(day, torch.Generator().manual_seed(0))
        >>> noisy.shape, bool((noisy[:, 0] == noisy[:, 1]).all()), bool((noisy - clean).abs().mean() > 0)
        (torch.Size([2, 3, 32, 32]), True, True)
    """

    gamma: tuple[float, float] = (0.6, 1.0)
    noise: tuple[float, float] = (3.0, 10.0)
    correlation: tuple[float, float] = (0.6, 1.2)
    jpeg_quality: tuple[int, int] = (70, 95)
    denoise: Denoise = "none"
    denoise_strength: float | None = None
    clip_highlights: int | None = None
    exposure_median: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        from nightday._preprocess import check_clip_highlights, check_denoise

        if self.denoise != "none":
            check_denoise(self.denoise, self.denoise_strength)
        check_clip_highlights(self.clip_highlights)
        _check_range("gamma", *self.gamma, 0.1, 10.0)
        _check_range("noise", *self.noise, 0.0, 128.0)
        _check_range("correlation", *self.correlation, 0.0, 5.0)
        _check_range("jpeg_quality", *self.jpeg_quality, 1, 100)
        if self.exposure_median is not None:
            _check_range("exposure_median", *self.exposure_median, 0.01, 0.99)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-serialisable).

        Example:
            >>> NightCamera(denoise="nlm").to_dict()["denoise"], NightCamera().to_dict()["gamma"]
            ('nlm', (0.6, 1.0))
        """
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NightCamera:
        """Inverse of :meth:`to_dict` (lists read back as tuples).

        Example:
            >>> import json
            >>> camera = NightCamera(noise=(2.0, 6.0), denoise="nlm")
            >>> NightCamera.from_dict(json.loads(json.dumps(camera.to_dict()))) == camera
            True
        """
        return strict_from_dict(cls, {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})

    def degrade(self, day: Tensor, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """Degrade a batch of day images; returns ``(noisy, clean)``.

        Args:
            day: ``(N, 3, H, W)`` RGB in ``[-1, 1]`` (the training tensors' range).
            generator: a CPU generator for the random draws (reproducible runs).

        Returns:
            Two ``(N, 3, H, W)`` tensors in ``[-1, 1]`` on ``day``'s device, each gray (three
            equal channels): the night-camera input and the clean target. No gradient.

        Example:
            >>> import torch
            >>> day = torch.rand(2, 3, 32, 32) * 2 - 1
            >>> noisy, clean = NightCamera().degrade(day, generator=torch.Generator().manual_seed(0))
            >>> noisy.shape, torch.equal(noisy[:, 0], noisy[:, 2]), bool((noisy - clean).abs().mean() > 0)
            (torch.Size([2, 3, 32, 32]), True, True)
        """
        if day.ndim != 4 or day.shape[1] != 3:
            raise ConfigError(f"NightCamera.degrade expects (N, 3, H, W) RGB, got shape {tuple(day.shape)}")
        with torch.no_grad():
            n = day.shape[0]
            x = ((day.detach().float().cpu() + 1) * 0.5).clamp(0, 1)
            gray = torch.einsum("nchw,c->nhw", x, torch.tensor(_LUMA)).clamp(0, 1)

            def draw(lo: float, hi: float) -> Tensor:
                return lo + (hi - lo) * torch.rand(n, 1, 1, generator=generator)

            clean = gray ** draw(*self.gamma)
            white = torch.randn(clean.shape, generator=generator)
            noise = torch.stack([_correlate(white[i], float(s)) for i, s in enumerate(draw(*self.correlation)[:, 0, 0])])
            sigma_levels = draw(*self.noise) / 255.0
            qualities = draw(*self.jpeg_quality)[:, 0, 0].round().int().tolist()
            base = clean if self.exposure_median is None else _auto_expose(clean, draw(*self.exposure_median))
            sigma = sigma_levels * 2 * (base * (1 - base)).clamp_min(0).sqrt()
            noisy = torch.round((base + sigma * noise).clamp(0, 1) * 255).to(torch.uint8).numpy()
            inputs = [self._pre_step(_jpeg(img, q)) for img, q in zip(noisy, qualities)]
            noisy_t = torch.from_numpy(np.stack(inputs)).float() / 255
        to_range = [t.unsqueeze(1).expand(-1, 3, -1, -1).mul(2).sub(1).to(day.device) for t in (noisy_t, clean)]
        return to_range[0].contiguous(), to_range[1].contiguous()


    def _pre_step(self, gray: np.ndarray) -> np.ndarray:
        """The translator's pre-step on a gray image (as RGB with three equal channels, then gray again)."""
        from nightday._preprocess import pre_step

        rgb = np.repeat(gray[..., None], 3, axis=2)
        return np.asarray(pre_step(rgb, self.denoise, self.denoise_strength,
                                   self.clip_highlights))[..., 0]


def _auto_expose(gray: Tensor, median: Tensor) -> Tensor:
    """``gray`` ``(N, H, W)`` in ``[0, 1]`` re-toned by the per-image gamma that puts its median at ``median``."""
    current = gray.flatten(1).median(dim=1).values.clamp(1e-3, 1 - 1e-3)
    exponent = median.view(-1).clamp(1e-3, 1 - 1e-3).log() / current.log()
    return gray.clamp_min(0) ** exponent.view(-1, 1, 1)


def _correlate(white: Tensor, sigma: float) -> Tensor:
    """White noise blurred by a Gaussian of ``sigma`` pixels and rescaled to unit standard deviation."""
    if sigma <= 0:
        return white
    radius = max(1, int(3 * sigma + 0.5))
    t = torch.arange(-radius, radius + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    # Separable blur: each axis scales the variance of white noise by sum(k^2), undone below.
    out = F.conv2d(F.pad(white[None, None], (radius, radius, 0, 0), mode="reflect"), k.view(1, 1, 1, -1))
    out = F.conv2d(F.pad(out, (0, 0, radius, radius), mode="reflect"), k.view(1, 1, -1, 1))
    return out[0, 0] / float(k.pow(2).sum())


def _jpeg(gray: np.ndarray, quality: int) -> np.ndarray:
    """Encode and decode an 8-bit gray image as JPEG (OpenCV)."""
    import cv2

    ok, buffer = cv2.imencode(".jpg", gray, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 2-D array
        raise ConfigError("OpenCV could not JPEG-encode a synthetic night image")
    decoded = cv2.imdecode(buffer, cv2.IMREAD_GRAYSCALE)
    if decoded is None:  # pragma: no cover - it decodes what it encoded
        raise ConfigError("OpenCV could not decode a synthetic night image")
    return np.asarray(decoded)
