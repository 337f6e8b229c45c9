"""Ordered parallel maps that read their input lazily, so a long job never holds all of it at once."""

from __future__ import annotations

import collections
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Executor, Future
from typing import Any, TypeVar

__all__ = ["bounded_map"]

R = TypeVar("R")


def bounded_map(executor: Executor, fn: Callable[..., R], args: Iterable[tuple[Any, ...]], window: int) -> Iterator[R]:
    """``fn(*a)`` for each ``a`` in ``args``, results in input order, at most ``window`` in flight.

    ``Executor.map`` submits every item before the first result comes back, which reads
    (decodes, translates) a whole query list into memory; this reads ``args`` only as far
    as ``window`` items ahead. The first exception is raised at its item, as with ``map``;
    the items not yet started are cancelled when the caller stops early.

    Example:
        >>> from concurrent.futures import ThreadPoolExecutor
        >>> with ThreadPoolExecutor(2) as pool:
        ...     list(bounded_map(pool, pow, ((i, 2) for i in range(5)), window=2))
        [0, 1, 4, 9, 16]
    """
    pending: collections.deque[Future[R]] = collections.deque()
    try:
        for item in args:
            pending.append(executor.submit(fn, *item))
            if len(pending) >= max(1, window):
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        for future in pending:
            future.cancel()
