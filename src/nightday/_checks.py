"""Argument checks shared by the public classes."""

from __future__ import annotations

import numpy as np

from nightday.errors import ConfigError


def whole_number(value: object, name: str, minimum: int = 1, meaning: str = "") -> int:
    """``value`` as an ``int``, once checked to be a whole number (numpy integers included, bools
    not) of at least ``minimum``.

    Raises:
        ConfigError: naming ``name``, the bound, ``meaning`` and the value given.

    Example:
        >>> whole_number(np.int64(3), "k")
        3
        >>> whole_number(0, "k", meaning="the references returned per query")
        Traceback (most recent call last):
        ...
        nightday.errors.ConfigError: k must be a whole number >= 1 (the references returned per query), got 0
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        note = f" ({meaning})" if meaning else ""
        raise ConfigError(f"{name} must be a whole number >= {minimum}{note}, got {value!r}")
    return int(value)


def check_workers(workers: object) -> int | None:
    """``workers`` (encoding threads) checked: ``None`` for all cores, else a whole number >= 1.

    Checked where a job is set up, so a bad value is refused before any folder or cache is made.

    Example:
        >>> check_workers(None), check_workers(2)
        (None, 2)
    """
    if workers is None:
        return None
    return whole_number(workers, "workers", meaning="encoding threads; leave it out (None) for all cores")
