"""The one progress-bar rule of nightday: shown on a terminal, or when asked.

Example:
    >>> from nightday._progress import progress_bar, show_progress
    >>> with progress_bar(3, "demo", "item", progress=False) as bar:
    ...     _ = bar.update(3)
    >>> show_progress(False), bar.disable, bar.total
    (False, True, 3)
"""

from __future__ import annotations

import sys
from typing import Any

__all__ = ["progress_bar", "show_progress"]


def show_progress(progress: bool | None) -> bool:
    """``progress`` if given, else whether stderr is a terminal (no bars in logs and CI)."""
    return sys.stderr.isatty() if progress is None else bool(progress)


def progress_bar(total: int, desc: str, unit: str, progress: bool | None, initial: int = 0) -> Any:
    """A tqdm bar that follows :func:`show_progress`."""
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, disable=not show_progress(progress))
