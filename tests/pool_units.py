"""Units for tests/test_executor.py's local-pool tests, in a module of their own: a spawned worker
imports the module a unit comes from, and this one imports nothing heavy (the test module takes a
worker ~1.5 s to import)."""
import os
import signal
import time
from pathlib import Path

STOPPABLE_S = 30  # a unit's "work": the test has failed if it ever ends


def pid_of(n: int) -> tuple[int, int]:
    time.sleep(0.05)  # long enough that both workers take units
    if n < 0:
        raise ValueError("a broken unit")
    return n, os.getpid()


def fail_while_another_runs(args) -> int:
    """Unit 0 fails once another unit is running; the others record their pid, then work."""
    folder, i = args
    if i == 0:
        deadline = time.monotonic() + 120  # a hang guard: the event is another unit's start
        while not list(Path(folder).glob("start-*")) and time.monotonic() < deadline:
            time.sleep(0.01)
        raise ValueError("unit 0 is broken")
    tmp = Path(folder, f".start-{i}")  # written, then renamed: unit 0 may fail (and this worker
    tmp.write_text(str(os.getpid()))    # be ended) the moment the name appears
    tmp.rename(Path(folder, f"start-{i}"))
    time.sleep(STOPPABLE_S)
    Path(folder, f"ran-{i}").touch()
    return i


def sigint_state(_) -> tuple[bool, bool]:
    return (signal.getsignal(signal.SIGINT) == signal.SIG_IGN,
            signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, []))


def stop_signal_state(_) -> list[tuple[bool, bool]]:
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, [])
    return [(signal.getsignal(s) == signal.SIG_IGN, s in blocked) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)]
