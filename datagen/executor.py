"""Run independent work units: in-process, on a local process pool, or on Ray.

A unit's output must be a pure function of its arguments, so the worker count never changes
the bytes written; results come back in unit order.
"""
from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterator, Sequence, TypeVar

from datagen import DatagenError

T = TypeVar("T")
R = TypeVar("R")

EXECUTORS = ("local", "ray")


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def map_units(fn: Callable[[T], R], units: Sequence[T], workers: int = 1,
              on_done: Callable[[R], None] | None = None, *, executor: str = "local",
              ray_address: str | None = None, max_in_flight: int | None = None,
              retries: int = 2) -> Iterator[R]:
    """Yield fn(unit) for each unit, in order; `on_done` sees each result as it completes.

    executor="local": in-process (workers <= 1) or a spawn process pool.
    executor="ray": Ray tasks on the cluster at `ray_address` (default: start or join a local
    Ray with `workers` CPUs); at most `max_in_flight` units are submitted or waiting to be
    yielded at once (default 2 x cluster CPUs), and a unit that raises or whose worker dies is
    retried `retries` times (a DatagenError is a user error and is not retried).
    """
    if executor == "local":
        return _map_local(fn, units, workers, on_done)
    if executor == "ray":
        return _map_ray(fn, units, workers, on_done, ray_address, max_in_flight, retries)
    raise DatagenError(f"unknown executor {executor!r}: expected one of {', '.join(EXECUTORS)}")


def _map_local(fn, units, workers, on_done):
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
        try:
            for f in futures:
                yield f.result()
        except BaseException:
            # fail fast: a broken unit (or Ctrl-C) should not wait for every queued one
            pool.shutdown(wait=False, cancel_futures=True)
            raise


# ---- Ray ----------------------------------------------------------------------------------------

class _UserError:
    """A DatagenError carried back as a value, so Ray does not retry it."""

    def __init__(self, message: str):
        self.message = message


def _run_unit(fn, unit):
    try:
        return fn(unit)
    except DatagenError as e:
        return _UserError(str(e))


def _import_ray():
    try:
        import ray
    except ImportError as e:
        raise DatagenError("executor 'ray' needs Ray: pip install 'datagen[ray]'") from e
    return ray


def ray_init(ray_address: str | None = None, workers: int | None = None):
    """Join the Ray at `ray_address` (or $RAY_ADDRESS), else start a local one with `workers` CPUs.

    A Ray already initialised in this process is reused as it is.
    """
    ray = _import_ray()
    if not ray.is_initialized():
        address = ray_address or os.environ.get("RAY_ADDRESS") or None
        kw = {} if address else {"num_cpus": max(1, workers or default_workers())}
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, **kw)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise DatagenError(f"cannot start or join Ray at {address or 'a new local instance'}: {e}") from e
    return ray


def _map_ray(fn, units, workers, on_done, ray_address, max_in_flight, retries):
    units = list(units)
    if not units:
        return
    ray = ray_init(ray_address, workers)
    if max_in_flight is None:
        max_in_flight = 2 * max(1, int(ray.cluster_resources().get("CPU", workers or 1)))
    max_in_flight = max(1, max_in_flight)
    task = ray.remote(max_retries=retries, retry_exceptions=True)(_run_unit)
    fn_ref = ray.put(fn)
    pending: dict = {}  # ObjectRef -> unit index
    done: dict[int, object] = {}  # finished, not yet yielded
    submitted = next_out = 0
    try:
        while next_out < len(units):
            # The window (running + finished-but-not-yielded) is bounded, so memory stays flat
            # even when an early unit is slow.
            while submitted < len(units) and submitted - next_out < max_in_flight:
                pending[task.remote(fn_ref, units[submitted])] = submitted
                submitted += 1
            if next_out not in done:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    i = pending.pop(ref)
                    try:
                        r = ray.get(ref)
                    except ray.exceptions.RayError as e:
                        cause = getattr(e, "cause", None) or e
                        raise DatagenError(f"unit {i} failed after {retries + 1} attempts: "
                                           f"{type(cause).__name__}: {cause}") from e
                    if isinstance(r, _UserError):
                        raise DatagenError(r.message)
                    if on_done:
                        on_done(r)
                    done[i] = r
                continue
            yield done.pop(next_out)
            next_out += 1
    finally:
        for ref in pending:  # an error or an abandoned generator: stop the rest
            try:
                ray.cancel(ref, force=True)
            except Exception:  # already finished or gone
                pass
