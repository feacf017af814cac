"""Work split over the CPU cores this process may use.

Warp runs a CPU kernel on one thread, but releases the GIL inside the launch, so one launch
split into parts launched from several threads runs on as many cores. The map builder's ray
casting and the matcher's scoring both split their launches this way (:func:`run_split`).
"""

from __future__ import annotations

import multiprocessing
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")

_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def usable_cpus() -> int:
    """The CPUs this process may run on: in a container ``cpu_count()`` reports the host's cores,
    and a thread per host core only thrashes."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, multiprocessing.cpu_count())


def split(count: int, parts: int) -> list[slice]:
    """``range(count)`` as up to ``parts`` contiguous slices of nearly equal length (none empty)."""
    if count < 0 or parts < 1:
        raise ValueError(f"count must be >= 0 and parts >= 1, got {count} and {parts}")
    parts = min(parts, count) or 1
    bounds = [count * i // parts for i in range(parts + 1)]
    return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]


def run_split(fn: Callable[[slice], T], count: int, *, threads: int) -> list[T]:
    """``fn(part)`` for each of up to ``threads`` slices of ``range(count)``, in order.

    With one thread (or one part) ``fn`` runs here; otherwise the parts run on a process-wide
    pool, which must only be given leaf work: an ``fn`` that itself waits on ``run_split``
    could wait on a thread that waits on it.
    """
    parts = split(count, threads)
    if len(parts) == 1:
        return [fn(parts[0])]
    return list(_shared_pool().map(fn, parts))


def _shared_pool() -> ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=usable_cpus(), thread_name_prefix="split")
        return _pool
