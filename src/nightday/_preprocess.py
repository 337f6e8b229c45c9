"""Classical image preprocessing shared by the translator and the localizer (denoising, highlight clipping).

Example:
    >>> import numpy as np
    >>> from nightday._preprocess import denoise
    >>> denoise(np.zeros((8, 8, 3), np.uint8), "gaussian").shape
    (8, 8, 3)
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from nightday.errors import ConfigError

__all__ = ["Denoise", "DENOISE_DEFAULT_STRENGTH", "denoise", "check_denoise", "clip_highlights",
           "check_clip_highlights", "pre_step"]

Denoise = Literal["none", "nlm", "gaussian"]

#: Default strength of each denoiser: NLM filter strength ``h`` (and ``hColor``) on 0-255
#: values; Gaussian sigma in pixels.
DENOISE_DEFAULT_STRENGTH: dict[str, float] = {"nlm": 5.0, "gaussian": 1.0}


def denoise(rgb: np.ndarray, method: Denoise, strength: float | None = None) -> np.ndarray:
    """Classical denoising of an RGB uint8 night query before encoding.

    Args:
        rgb: ``(H, W, 3)`` uint8 image.
        method: ``"nlm"`` (OpenCV's non-local means, ``fastNlMeansDenoisingColored``
            with ``h = hColor = strength``, 7x7 patches, 21x21 search window),
            ``"gaussian"`` (Gaussian blur of sigma ``strength``) or ``"none"``.
        strength: see ``method``; default :data:`DENOISE_DEFAULT_STRENGTH`.

    Returns:
        The denoised uint8 image (the input itself for ``"none"``).

    Raises:
        ConfigError: unknown method or a non-positive strength.

    Example:
        >>> import numpy as np
        >>> noisy = np.random.default_rng(0).integers(100, 140, (32, 32, 3)).astype(np.uint8)
        >>> bool(denoise(noisy, "gaussian").std() < noisy.std())
        True
    """
    import cv2

    value = check_denoise(method, strength)
    if method == "none":
        return rgb
    if method == "nlm":
        return cv2.fastNlMeansDenoisingColored(np.ascontiguousarray(rgb), None, value, value, 7, 21)
    return cv2.GaussianBlur(rgb, (0, 0), value, borderType=cv2.BORDER_REFLECT)


def check_denoise(method: str, strength: float | None) -> float:
    """The strength :func:`denoise` uses for ``method``, after checking both.

    Raises:
        ConfigError: unknown method or a non-positive strength.

    Example:
        >>> check_denoise("nlm", None)
        5.0
    """
    if method == "none":
        return 0.0
    if method not in DENOISE_DEFAULT_STRENGTH:
        raise ConfigError(f"denoise must be 'none', 'nlm' or 'gaussian', got {method!r}")
    value = DENOISE_DEFAULT_STRENGTH[method] if strength is None else float(strength)
    if not value > 0:
        raise ConfigError(f"denoise strength must be positive, got {strength!r}")
    return value


def clip_highlights(rgb: np.ndarray, level: int | None) -> np.ndarray:
    """Every channel value above ``level`` set to ``level`` (``None``: the image unchanged).

    At night the lamps and the walls they light are saturated blobs whose edges dense SIFT
    reads as structure that the day images do not have; clipping them flattens the brightest
    regions. On Gardens Point (non-local means h=5 first, night_right 000-049, which no
    nightday translator chose anything on, against all 100 day frames) clipping at 160-220
    raised day_left Recall@1 from 0.50 to 0.58-0.64 and kept day_right at 0.70-0.72
    (docs/demo.md, session 13).

    Args:
        rgb: ``(H, W, 3)`` uint8 image.
        level: the highest value kept, 1-254; ``None`` turns clipping off.

    Raises:
        ConfigError: ``level`` outside 1-254.

    Example:
        >>> import numpy as np
        >>> clip_highlights(np.array([[[10, 200, 255]]], np.uint8), 180).tolist()
        [[[10, 180, 180]]]
    """
    value = check_clip_highlights(level)
    if value is None:
        return rgb
    return np.minimum(rgb, np.uint8(value))


def check_clip_highlights(level: int | None) -> int | None:
    """``level`` as :func:`clip_highlights` takes it, after checking it.

    Raises:
        ConfigError: not an integer in 1-254.

    Example:
        >>> check_clip_highlights(200)
        200
    """
    if level is None:
        return None
    if isinstance(level, bool) or int(level) != level or not 1 <= int(level) <= 254:
        raise ConfigError(f"clip_highlights must be an integer level in 1-254 (or None: off), got {level!r}")
    return int(level)


def pre_step(rgb: np.ndarray, method: Denoise, strength: float | None, clip: int | None) -> np.ndarray:
    """The classical night pre-step in its one order: :func:`denoise`, then :func:`clip_highlights`.

    Example:
        >>> import numpy as np
        >>> int(pre_step(np.full((8, 8, 3), 250, np.uint8), "gaussian", 1.0, 200).max())
        200
    """
    return clip_highlights(denoise(rgb, method, strength), clip)
