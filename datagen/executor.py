"""Run independent work units: in-process, on a local process pool, or (later) on Ray.

A unit's output must be a pure function of its arguments, so the worker count never changes
the bytes written; results come back in unit order.
"""
from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterable, Iterator, Sequence, TypeVar

T = TypeVar("T")
R = TypeVar("R")


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def map_units(fn: Callable[[T], R], units: Sequence[T], workers: int = 1,
              on_done: Callable[[R], None] | None = None) -> Iterator[R]:
    """Yield fn(unit) for each unit, in order; `on_done` sees each result as it completes."""
    if workers <= 1 or len(units) <= 1:
        for u in units:
            r = fn(u)
            if on_done:
                on_done(r)
            yield r
        return
    ctx = mp.get_context("spawn")  # torch/OpenCV threads and fork do not mix
    with ProcessPoolExecutor(max_workers=min(workers, len(units)), mp_context=ctx) as pool:
        futures = [pool.submit(fn, u) for u in units]
        if on_done:
            for f in futures:
                f.add_done_callback(lambda f: on_done(f.result()) if not f.exception() else None)
        for f in futures:
            yield f.result()
