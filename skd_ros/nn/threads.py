"""Independent GIL-free calls (the numba kernels) run side by side on the threads torch may use.

One pool for the process, made on first use, so a scan does not start threads of its own; how
many calls run at once follows ``torch.get_num_threads()`` at the time of the call (1: in order,
on the caller's thread).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import torch

T = TypeVar('T')
_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def workers() -> int:
    """How many calls :func:`run_parallel` runs at once now (torch's CPU thread count)."""
    return max(1, torch.get_num_threads())


def run_parallel(calls: Sequence[Callable[[], T]]) -> list[T]:
    """Return ``[call() for call in calls]``, the calls spread over :func:`workers` threads."""
    n = min(len(calls), workers())
    if n <= 1:
        return [call() for call in calls]
    groups = [calls[i::n] for i in range(n)]  # each thread runs its share in order
    jobs = [_shared_pool().submit(_run_all, group) for group in groups[1:]]
    results = [None] * len(calls)
    results[0::n] = _run_all(groups[0])  # the caller's thread takes a share too
    for i, job in enumerate(jobs, start=1):
        results[i::n] = job.result()
    return results


def _run_all(calls: Sequence[Callable[[], T]]) -> list[T]:
    return [call() for call in calls]


def _shared_pool() -> ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=os.cpu_count() or 2, thread_name_prefix='skd')
        return _pool
