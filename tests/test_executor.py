"""map_units: local and Ray give the same results in unit order; Ray bounds in-flight work and retries."""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from datagen import DatagenError
from datagen.cli import app
from datagen.runtime.executor import check_workers, map_units, probe_ray_address
from conftest import live_members, pid_alive

# Ray workers cannot import this test module: ship its functions by value.
try:
    from ray import cloudpickle
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
except ImportError:  # pragma: no cover - the Ray tests skip
    pass


def slow_square(n: int) -> tuple[int, int]:
    time.sleep((n * 7 % 5) * 0.01)  # completions come back out of order
    return n, n * n


def mark_start(args) -> int:
    folder, i = args
    Path(folder, f"start-{i}").touch()
    return i


def flaky(args) -> str:
    """Fails the first time a unit runs (a marker file remembers), succeeds after."""
    folder, i, how = args
    marker = Path(folder, f"tried-{i}")
    if i % 2 == 1 and not marker.exists():
        marker.touch()
        if how == "crash":
            os._exit(1)  # the worker process dies
        raise RuntimeError(f"transient failure of unit {i}")
    return f"ok-{i}"


def user_error(args) -> None:
    folder, i = args
    Path(folder, f"attempt-{i}-{time.monotonic_ns()}").touch()
    raise DatagenError(f"pano-{i}.jpg: not an equirectangular image")


def test_local_and_ray_identical_in_order(ray_session):
    units = list(range(12))
    expected = [(n, n * n) for n in units]
    seen = []
    assert list(map_units(slow_square, units, 1)) == expected
    assert list(map_units(slow_square, units, 2)) == expected
    assert list(map_units(slow_square, units, 2, seen.append, executor="ray")) == expected
    assert sorted(seen) == expected  # on_done saw every unit once (in completion order)


def test_ray_bounds_in_flight(ray_session, tmp_path):
    """A slow consumer: never more than max_in_flight units past the last one it took."""
    m = 3
    started_when_taken = []
    for k, i in enumerate(map_units(mark_start, [(str(tmp_path), i) for i in range(16)], 2,
                                    executor="ray", max_in_flight=m)):
        assert i == k
        time.sleep(0.1)  # plenty of time for every unit to run if nothing held them back
        started_when_taken.append(len(list(tmp_path.glob("start-*"))))
    assert all(s <= k + m for k, s in enumerate(started_when_taken)), started_when_taken
    assert started_when_taken[-1] == 16


@pytest.mark.parametrize("how", ["raise", "crash"])
def test_ray_retries_a_failing_unit(ray_session, tmp_path, how):
    units = [(str(tmp_path), i, how) for i in range(4)]
    assert list(map_units(flaky, units, 2, executor="ray", retries=2)) == [f"ok-{i}" for i in range(4)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tried-1", "tried-3"]  # they did fail once


def test_ray_gives_up_after_retries(ray_session, tmp_path):
    with pytest.raises(DatagenError, match="unit 1 failed after 1 attempts.*transient failure of unit 1"):
        list(map_units(flaky, [(str(tmp_path), i, "raise") for i in range(2)], 2, executor="ray", retries=0))


def test_ray_does_not_retry_user_errors(ray_session, tmp_path):
    with pytest.raises(DatagenError, match="pano-0.jpg: not an equirectangular image"):
        list(map_units(user_error, [(str(tmp_path), 0)], 1, executor="ray", retries=2))
    assert len(list(tmp_path.glob("attempt-0-*"))) == 1


def test_ray_missing_is_a_clear_error(monkeypatch):
    import datagen.runtime.executor as ex
    monkeypatch.setitem(sys.modules, "ray", None)  # as if `pip install .[ray]` was not run
    with pytest.raises(DatagenError, match=r"needs Ray: pip install"):
        list(ex.map_units(abs, [1, 2], 2, executor="ray"))


def test_unknown_executor():
    with pytest.raises(DatagenError, match="unknown executor 'spark'"):
        map_units(abs, [1], executor="spark")


def test_local_pool_fails_fast_and_stops_the_running_units(tmp_path):
    """A unit fails while another runs: map_units raises at once, the running unit's worker is
    ended (not left to finish its work), and the queued units never start."""
    from pool_units import fail_while_another_runs
    units = [(str(tmp_path), i) for i in range(12)]
    with pytest.raises(ValueError, match="unit 0 is broken"):
        list(map_units(fail_while_another_runs, units, workers=2))
    started = {p.name: int(p.read_text()) for p in tmp_path.glob("start-*")}
    assert started, "no unit was running when unit 0 failed"
    # 2 workers: unit 1, and at most the one the failed worker took next
    assert set(started) <= {"start-1", "start-2"}, sorted(started)
    assert not [pid for pid in started.values() if pid_alive(pid)], "a running unit's worker outlived the failure"
    assert not list(tmp_path.glob("ran-*")), "a running unit was waited for instead of stopped"


# ---- one pool for a stage's waves ----------------------------------------------------------------

def test_a_shared_pool_starts_its_workers_once_and_a_failure_ends_them():
    """Waves on one LocalPool run on the same two workers (in unit order); a failing unit ends
    them, as map_units's own pool's, and the next wave starts new ones; leaving the block ends
    the rest."""
    from datagen.runtime.executor import LocalPool
    from pool_units import pid_of  # a small module: the workers import it, not this one
    with LocalPool(2) as pool:
        first = list(map_units(pid_of, range(8), 2, pool=pool))
        second = list(map_units(pid_of, range(8), 2, pool=pool))
        assert [n for n, _ in first] == [n for n, _ in second] == list(range(8))
        workers = {pid for _, pid in first}
        assert len(workers) == 2 and {pid for _, pid in second} == workers and os.getpid() not in workers
        with pytest.raises(ValueError, match="a broken unit"):
            list(map_units(pid_of, [0, 1, -1, 3, 4, 5], 2, pool=pool))
        assert not [pid for pid in workers if pid_alive(pid)], "a failed wave left its workers running"
        third = {pid for _, pid in map_units(pid_of, range(4), 2, pool=pool)}
        assert third and not third & workers
    assert not [pid for pid in third if pid_alive(pid)]


def test_the_pair_stage_starts_one_pool_for_all_its_waves(tmp_path, streets_dir, monkeypatch):
    from datagen.pairs.stage import pair_dataset
    from datagen.runtime import executor
    from pair_support import KW, SMALL, copy_dir
    pools, real = [], executor._new_pool
    monkeypatch.setattr(executor, "_new_pool", lambda n: pools.append(n) or real(n))
    s = pair_dataset(copy_dir(streets_dir, tmp_path / "d"), workers=2, **SMALL, **KW)
    assert s.pairs > 0 and {w for w, (n, _) in s.waves.items() if n > 1} >= {"partition", "units", "shuffle"}, s.waves
    assert pools == [2]


# ---- Ctrl-C -----------------------------------------------------------------------------------

UNITS_PY = '''
import os, time
from pathlib import Path

def sleepy(args):
    folder, i = args
    tmp = Path(folder, f".start-{i}")  # written, then renamed: the test reads it once it appears
    tmp.write_text(str(os.getpid()))
    tmp.rename(Path(folder, f"start-{i}"))
    time.sleep(3600)  # never ends within the test: stopped, or the test times out
    Path(folder, f"done-{i}").touch()
    return i
'''

DRIVER_PY = '''
import os, signal, sys, time
from pathlib import Path
if __name__ == "__mp_main__":  # a worker re-imports this file before its initializer runs
    blocked = signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, [])
    tmp = Path(sys.argv[1], f".boot-{os.getpid()}")  # written, then renamed: read once it appears
    tmp.write_text(str(blocked))
    tmp.rename(Path(sys.argv[1], f"boot-{os.getpid()}"))
    if sys.argv[2] == "hold":
        time.sleep(3600)
if __name__ == "__main__":
    from datagen.runtime.executor import map_units
    import units
    print("mapping", flush=True)
    try:
        list(map_units(units.sleepy, [(sys.argv[1], i) for i in range(6)], 2, on_done=print))
    except KeyboardInterrupt:
        sys.exit(130)
'''
HANG_GUARD_S = 120  # waits below are for events; this only ends a run that hangs


def wait_for(predicate, what: str) -> None:
    deadline = time.monotonic() + HANG_GUARD_S
    while not predicate():
        assert time.monotonic() < deadline, f"gave up waiting: {what}"
        time.sleep(0.01)


def _interrupt(tmp_path, boot: str, ready) -> subprocess.CompletedProcess:
    """Run DRIVER_PY (workers held at boot or in their units), wait for `ready(marks)`, Ctrl-C the
    group; return when the parent has exited and its group is empty."""
    (tmp_path / "units.py").write_text(UNITS_PY)
    (tmp_path / "driver.py").write_text(DRIVER_PY)
    marks = tmp_path / "marks"
    marks.mkdir()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    p = subprocess.Popen([sys.executable, str(tmp_path / "driver.py"), str(marks), boot],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
                         start_new_session=True)  # its own group: the signal a terminal sends on Ctrl-C
    try:
        assert p.stdout.readline() == "mapping\n"
        wait_for(lambda: ready(marks), "the workers")
        os.killpg(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=HANG_GUARD_S)  # the units never end: only a stop ends the run
        wait_for(lambda: not live_members(p.pid), "the process group to empty")
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


def test_ctrl_c_stops_busy_local_workers(tmp_path):
    """Ctrl-C while both workers run a unit that never ends: the parent stops them, no tracebacks
    (workers ignore SIGINT; no CancelledError from the on_done callbacks of cancelled units)."""
    r = _interrupt(tmp_path, "run", lambda marks: len(list(marks.glob("start-*"))) == 2)
    assert r.returncode == 130, r.stderr
    assert r.stderr == "", r.stderr
    pids = [int(p.read_text()) for p in (tmp_path / "marks").glob("start-*")]
    assert len(pids) == 2 and not [pid for pid in pids if pid_alive(pid)]
    assert not list((tmp_path / "marks").glob("done-*"))


def test_ctrl_c_while_workers_start(tmp_path):
    """Ctrl-C while the workers are still booting (held in their import): they start with SIGINT
    blocked, so none prints a KeyboardInterrupt (the parent stops them)."""
    r = _interrupt(tmp_path, "hold", lambda marks: len(list(marks.glob("boot-*"))) == 2)
    assert r.returncode == 130, r.stderr
    assert "Traceback" not in r.stderr and "KeyboardInterrupt" not in r.stderr, r.stderr
    boots = {int(p.name.split("-")[1]): p.read_text() for p in (tmp_path / "marks").glob("boot-*")}
    assert list(boots.values()) == ["True", "True"]  # SIGINT blocked from the first instruction on
    assert not [pid for pid in boots if pid_alive(pid)]
    assert not list((tmp_path / "marks").glob("start-*"))


def test_local_workers_ignore_sigint():
    """Ctrl-C reaches every process of the group: workers ignore it (the parent stops them),
    and the parent's own SIGINT handling is as before the pool. So with SIGTERM and SIGHUP (a
    scheduler or a closed terminal may signal the whole group)."""
    from pool_units import sigint_state, stop_signal_state
    before = signal.getsignal(signal.SIGINT)
    assert list(map_units(sigint_state, [0, 1], 2)) == [(True, False)] * 2
    assert list(map_units(stop_signal_state, [0, 1], 2)) == [[(True, False)] * 3] * 2
    assert signal.getsignal(signal.SIGINT) is before
    assert not {signal.SIGINT, signal.SIGTERM, signal.SIGHUP} & signal.pthread_sigmask(signal.SIG_BLOCK, [])


# ---- one seed, worker and executor rule for every command ---------------------------------------

def test_check_workers():
    assert check_workers(None) is None and check_workers(3) == 3 and check_workers(np.int64(2)) == 2
    for bad, msg in [(0, ">= 1, got 0"), (-1, ">= 1, got -1"), (2.0, "an integer"), ("2", "an integer"),
                     (True, "an integer")]:
        with pytest.raises(DatagenError, match=f"workers must be {msg}"):
            check_workers(bad)


def _cli(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def _one_line_error(r, needle: str) -> None:
    assert r.exit_code == 2, r.output
    assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.output


@pytest.mark.parametrize("option,value,needle", [("--seed", -1, "seed -1 is outside [0, 2**63 - 1]"),
                                                 ("--seed", 2 ** 64, f"seed {2 ** 64} is outside"),
                                                 ("--workers", 0, "workers must be >= 1, got 0")])
@pytest.mark.parametrize("command", ["render", "pair", "synth"])
def test_seed_and_workers_rule(command, option, value, needle, tmp_path):
    target = {"render": ["--out", tmp_path / "o"], "pair": [tmp_path / "o"], "synth": ["--out", tmp_path / "o"]}
    r = _cli(command, *target[command], option, value)
    _one_line_error(r, needle.replace("2**63 - 1", str(2 ** 63 - 1)))
    assert not (tmp_path / "o").exists()  # refused before anything was written


@pytest.mark.parametrize("command", ["preview", "train"])
def test_seed_rule_of_the_other_commands(command, tmp_path):
    args = {"preview": ["preview", tmp_path], "train": ["train", tmp_path, "--out", tmp_path / "run"]}[command]
    _one_line_error(_cli(*args, "--seed", -1), "seed -1 is outside")


def test_pair_seeds_never_alias(tmp_path):
    """2**32 is not 0 in disguise (it was: the seed was masked to 32 bits); equal seeds agree."""
    src = tmp_path / "views"
    r = _cli("render", "--out", src, "--views-per-pano", 6, "--size", 32, "--workers", 1)
    assert r.exit_code == 0, r.output
    order = {}
    for name, seed in [("a", 0), ("b", 2 ** 32), ("c", 0)]:
        shutil.copytree(src, tmp_path / name)
        r = _cli("pair", tmp_path / name, "--seed", seed, "--test-pairs", 4, "--workers", 1)
        assert r.exit_code == 0, r.output
        t = pq.read_table(tmp_path / name / "pairs.parquet")
        order[name] = list(zip(t["view1"].to_pylist(), t["view2"].to_pylist()))
    assert order["a"] == order["c"]
    assert order["a"] != order["b"]


@pytest.mark.parametrize("command", ["render", "pair"])
def test_ray_address_needs_executor_ray(command, tmp_path):
    target = ["--out", tmp_path / "o"] if command == "render" else [tmp_path / "o"]
    _one_line_error(_cli(command, *target, "--ray-address", "10.0.0.1:6379"),
                    "--ray-address 10.0.0.1:6379: needs --executor ray")


@pytest.mark.parametrize("command", ["render", "pair"])
def test_unreachable_ray_fails_fast(command, tmp_path):
    target = ["--out", tmp_path / "o"] if command == "render" else [tmp_path / "o"]
    t = time.monotonic()
    r = _cli(command, *target, "--executor", "ray", "--ray-address", "127.0.0.1:1")
    _one_line_error(r, "cannot reach Ray at 127.0.0.1:1: Connection refused")
    assert time.monotonic() - t < 5  # was: GCS errors for ever
    assert not (tmp_path / "o").exists()


def test_silent_port_is_not_a_ray_head():
    """A port that accepts connections but never speaks gRPC: refused within the probe timeout."""
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        t = time.monotonic()
        with pytest.raises(DatagenError, match=r"cannot reach Ray at 127.0.0.1:\d+: no answer within 0.5 s"):
            probe_ray_address(f"127.0.0.1:{srv.getsockname()[1]}", timeout=0.5)
        assert time.monotonic() - t < 3


def test_other_server_is_not_a_ray_head():
    """Something else listens there (an SSH server, say): named as such, at once."""
    import threading

    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)

        def banner():
            conn, _ = srv.accept()
            with conn:
                conn.sendall(b"SSH-2.0-OpenSSH_9.6\r\n")
                time.sleep(0.5)
        threading.Thread(target=banner, daemon=True).start()
        with pytest.raises(DatagenError, match="something listens there, but it is not a Ray head node"):
            probe_ray_address(f"127.0.0.1:{srv.getsockname()[1]}")


def test_probe_accepts_a_real_ray_head(ray_session):
    probe_ray_address(ray_session.get_runtime_context().gcs_address)  # gRPC answers the preface
