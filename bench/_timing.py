"""Timing shared by the benchmarks."""

from __future__ import annotations

import statistics
import time

import warp as wp


def timed(fn, repeat: int) -> float:
    """Median seconds of ``fn()`` over ``repeat`` runs, after one warm-up run, device synchronized."""
    fn()
    times = []
    for _ in range(repeat):
        wp.synchronize()
        start = time.perf_counter()
        fn()
        wp.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times)
