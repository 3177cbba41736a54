"""Run independent work units: in-process, on a local process pool, or on Ray.

A unit's output must be a pure function of its arguments, so the worker count never changes
the bytes written; results come back in unit order.
"""
from __future__ import annotations

import contextlib
import multiprocessing as mp
import operator
import os
import signal
import socket
import threading
from concurrent.futures import ProcessPoolExecutor, wait
from typing import Callable, Iterator, Sequence, TypeVar

from datagen import DatagenError

T = TypeVar("T")
R = TypeVar("R")

EXECUTORS = ("local", "ray")


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def check_workers(workers, name: str = "workers") -> int | None:
    """The one worker rule of every command: an integer >= 1, or None for the default."""
    if workers is None:
        return None
    try:
        if isinstance(workers, bool):
            raise TypeError
        n = operator.index(workers)  # int or numpy integer; not 2.0, not "2"
    except TypeError:
        raise DatagenError(f"{name} must be an integer, got {workers!r}") from None
    if n < 1:
        raise DatagenError(f"{name} must be >= 1, got {n}")
    return n


def check_executor(executor: str, ray_address: str | None = None, *, probe: bool = True) -> None:
    """A known executor; a Ray address only with executor 'ray' (elsewhere it would be ignored),
    and one that answers (`probe`), so that a typo fails before any work."""
    if executor not in EXECUTORS:
        raise DatagenError(f"unknown executor {executor!r}: expected one of {', '.join(EXECUTORS)}")
    if ray_address is not None and executor != "ray":
        raise DatagenError(f"--ray-address {ray_address}: needs --executor ray")
    if probe and ray_address:
        probe_ray_address(ray_address)


class LocalPool:
    """One spawn process pool for the map_units calls of a stage (its waves): the workers start
    once, not once a wave (each start imports the stage's modules, ~1 s of CPU). A context
    manager; map_units(..., pool=it) with the same worker count runs its local units there. A
    failure or a stop ends its workers, as map_units's own pool's; a later call starts new ones."""

    def __init__(self, workers: int):
        self.workers = workers
        self._pool: ProcessPoolExecutor | None = None

    def executor(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = _new_pool(self.workers)
        return self._pool

    def stop(self) -> None:
        if self._pool is not None:
            pool, self._pool = self._pool, None
            _stop(pool)

    def __enter__(self) -> "LocalPool":
        return self

    def close(self) -> None:
        """After the last wave: wait for the workers to exit."""
        if self._pool is not None:
            pool, self._pool = self._pool, None
            pool.shutdown(wait=True, cancel_futures=True)

    def __exit__(self, kind, value, tb) -> None:
        self.stop() if kind is not None else self.close()


def _new_pool(workers: int) -> ProcessPoolExecutor:
    ctx = mp.get_context("spawn")  # torch/OpenCV threads and fork do not mix
    return ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init)


def map_units(fn: Callable[[T], R], units: Sequence[T], workers: int = 1,
              on_done: Callable[[R], None] | None = None, *, executor: str = "local",
              ray_address: str | None = None, max_in_flight: int | None = None,
              retries: int = 2, pool: LocalPool | None = None) -> Iterator[R]:
    """Yield fn(unit) for each unit, in order; `on_done` sees each result as it completes.

    executor="local": in-process (workers <= 1) or a spawn process pool (`pool`'s, when it has
    `workers` workers, else one for this call).
    executor="ray": Ray tasks on the cluster at `ray_address` (default: start or join a local
    Ray with `workers` CPUs); at most `max_in_flight` units are submitted or waiting to be
    yielded at once (default 2 x cluster CPUs), and a unit that raises or whose worker dies is
    retried `retries` times (a DatagenError is a user error and is not retried).
    """
    check_executor(executor, ray_address, probe=False)  # ray_init probes
    workers = default_workers() if workers is None else check_workers(workers)
    if executor == "ray":
        return _map_ray(fn, units, workers, on_done, ray_address, max_in_flight, retries)
    return _map_local(fn, units, workers, on_done, pool if pool is not None and pool.workers == workers else None)


def _map_local(fn, units, workers, on_done, shared: LocalPool | None):
    if workers <= 1 or len(units) <= 1:
        for u in units:
            r = fn(u)
            if on_done:
                on_done(r)
            yield r
        return
    local = shared if shared is not None else LocalPool(min(workers, len(units)))  # shared: the stage closes it
    pool = local.executor()
    try:
        with _signals_blocked():  # the workers start (spawn) inside submit
            futures = [pool.submit(fn, u) for u in units]
        if on_done:
            for f in futures:
                f.add_done_callback(lambda f: _report(f, on_done))
        for f in futures:
            while not f.done():  # wake now and then: see WAKE_S
                wait([f], timeout=WAKE_S)
            yield f.result()
    except BaseException:
        # Fail fast: a broken unit, Ctrl-C or an abandoned generator stops the queued units and
        # the running ones (their temporaries are removed by the output lock or the next run).
        local.stop()
        raise
    finally:
        if shared is None:
            local.close()


# CPython runs signal handlers in the main thread only, and a signal the kernel hands to another
# thread (a library's thread pool; it happens when the main thread already has one pending, or
# after a stopped process resumes) does not interrupt the main thread's wait: it would act only
# when the next unit ends. The driver waits WAKE_S at a time, so a stop signal acts within it.
WAKE_S = 0.2


def _report(future, on_done) -> None:
    if not future.cancelled() and future.exception() is None:
        on_done(future.result())


# What stops a command: Ctrl-C (the terminal's whole process group), SIGTERM (`kill`, a scheduler,
# a container's stop; to the parent or the whole group) and SIGHUP (the terminal closed). The parent
# handles them (the command line runs under stop_signals, which turns SIGTERM and SIGHUP into
# KeyboardInterrupt) and stops its workers; the workers ignore them, so a signal to the whole group
# cannot kill one mid-unit before the parent knows.
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


class Stopped(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread: every cleanup Ctrl-C gets, this gets too."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _stopped(signum, frame):
    for s in (signal.SIGTERM, signal.SIGHUP):  # a second one must not cut the cleanup short
        signal.signal(s, signal.SIG_IGN)
    raise Stopped(signum)


@contextlib.contextmanager
def stop_signals():
    """SIGTERM and SIGHUP raise Stopped (a KeyboardInterrupt) for the block; the main thread only.
    A signal already handled or ignored (`nohup` ignores SIGHUP) is left as it is."""
    old = {}
    try:
        for s in (signal.SIGTERM, signal.SIGHUP):
            if signal.getsignal(s) == signal.SIG_DFL:
                old[s] = signal.signal(s, _stopped)
    except ValueError:  # not the main thread (an embedding application): leave its signals alone
        pass
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _worker_init() -> None:
    """Workers ignore the stop signals; the parent alone handles them and stops the workers."""
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, set(STOP_SIGNALS))


@contextlib.contextmanager
def _signals_blocked():
    """Start child processes with the stop signals blocked (the mask survives exec), so a Ctrl-C
    while a worker is still importing cannot print its traceback, nor a SIGTERM to the group kill
    it; _worker_init then ignores them. Only this thread's mask changes: the parent still sees a
    signal (through another thread at once, or when the mask is restored)."""
    if not hasattr(signal, "pthread_sigmask") or threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, set(STOP_SIGNALS))
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _stop(pool: ProcessPoolExecutor) -> None:
    """Cancel the queued units, end the running ones and wait until every worker is gone."""
    # The stdlib has no public way to stop busy workers before Python 3.14 (terminate_workers);
    # take them before shutdown forgets them.
    procs = list((getattr(pool, "_processes", None) or {}).values())
    manager = getattr(pool, "_executor_manager_thread", None)
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.kill()  # SIGKILL: workers ignore SIGTERM (the outputs they leave are temporaries)
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(10)
    # The pool's manager thread closes its wake-up pipe once it sees the workers gone; if that
    # happens while the interpreter exits, the stdlib's exit hook writes to the closed pipe and
    # prints "Exception ignored ... Bad file descriptor" (a race fixed in Python 3.12): let it finish.
    if manager is not None:
        with contextlib.suppress(Exception):
            manager.join(10)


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


PROBE_TIMEOUT_S = 5.0
_HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
_HTTP2_SETTINGS = 0x4  # frame type of the first frame a gRPC (HTTP/2) server sends


def probe_ray_address(address: str, timeout: float = PROBE_TIMEOUT_S) -> None:
    """Fail in seconds, naming the address, where ray.init would retry for many minutes.

    'host:port' or 'ray://host:port' must accept a TCP connection and answer like a gRPC server
    (Ray's GCS and Ray Client both are one): an HTTP/2 SETTINGS frame in reply to the client
    preface. Other forms ('auto', 'local') are left to Ray.
    """
    target = address.split("://", 1)[1] if address.startswith("ray://") else address
    host, sep, port = target.rpartition(":")
    if "://" in target or not sep or not port.isdigit():
        return
    host = host.strip("[]")  # [::1]:6379
    why = None
    try:
        with socket.create_connection((host, int(port)), timeout=timeout) as s:
            if os.environ.get("RAY_USE_TLS", "0") in ("0", "", "false", "False"):
                s.sendall(_HTTP2_PREFACE)
                head = b""
                while len(head) < 9:  # a frame header: length (3 bytes), type, flags, stream id
                    got = s.recv(9 - len(head))
                    if not got:
                        break
                    head += got
                if len(head) < 4 or head[3] != _HTTP2_SETTINGS:
                    why = "something listens there, but it is not a Ray head node (no gRPC reply)"
    except socket.timeout:
        why = f"no answer within {timeout:g} s"
    except OSError as e:
        why = getattr(e, "strerror", None) or str(e) or type(e).__name__
    if why:
        raise DatagenError(f"cannot reach Ray at {address}: {why}")


def ray_init(ray_address: str | None = None, workers: int | None = None):
    """Join the Ray at `ray_address` (or $RAY_ADDRESS), else start a local one with `workers` CPUs.

    A Ray already initialised in this process is reused as it is. An address that does not
    answer fails within seconds (probe_ray_address) instead of ray.init's endless retries.
    """
    ray = _import_ray()
    if not ray.is_initialized():
        address = ray_address or os.environ.get("RAY_ADDRESS") or None
        if address:
            probe_ray_address(address)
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
