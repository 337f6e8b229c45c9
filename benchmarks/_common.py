"""Shared helpers of the benchmark scripts: timing, the matmul yardstick, tables."""

from __future__ import annotations

import os
import platform
import resource
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def median_time(fn: Callable[[], Any], repeats: int = 5, warmup: int = 1) -> float:
    """Median wall time of ``fn`` over ``repeats`` runs, after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def matmul_yardstick(rows: int, inner: int = 128, cols: int = 128, repeats: int = 5) -> tuple[float, float]:
    """Median seconds of one float32 ``(rows x inner) @ (inner x cols)`` numpy matmul, and its GFLOP/s."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((rows, inner), dtype=np.float32)
    b = rng.standard_normal((inner, cols), dtype=np.float32)
    seconds = median_time(lambda: a @ b, repeats)
    return seconds, 2.0 * rows * inner * cols / seconds / 1e9


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def machine() -> str:
    """One line describing the machine."""
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def table(rows: list[list[str]], header: list[str]) -> str:
    """A plain-text table with right-aligned numeric columns."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    line = lambda r: "  ".join(str(c).ljust(w) if i == 0 else str(c).rjust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
    return "\n".join([line(header), "  ".join("-" * w for w in widths), *map(line, rows)])


def positives_of(query_frames: list[int], ref_frames: list[int]) -> list[list[int]]:
    """Each query's correct references: frames within the demo's ``TOLERANCE`` (2) of its own."""
    # imported here: kapture_interop.py imports this module from an environment without nightday
    from nightday.demo import TOLERANCE

    return [[j for j, r in enumerate(ref_frames) if abs(r - q) <= TOLERANCE] for q in query_frames]
