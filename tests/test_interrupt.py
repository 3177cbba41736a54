"""Ctrl-C during `datagen render`: one line, exit 130, no temporaries, no workers left; a rerun
resumes and gives the bytes of an uninterrupted run."""
from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from datagen.storage import LOCK_NAME
from conftest import SAMPLE_PANORAMAS as PANORAMAS, live_members

DATAGEN = [sys.executable, "-m", "datagen"]
HANG_GUARD_S = 120  # waits here are for events (a unit done, a worker inside a write); this ends a hang


def tree(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def many_panos(tmp_path_factory):
    """Eight panoramas (the samples, repeated under new names): eight work units."""
    src = sorted(PANORAMAS.glob("*.jpg"))
    folder = tmp_path_factory.mktemp("many")
    for i in range(8):
        shutil.copy(src[i % len(src)], folder / f"p{i}.jpg")
    return folder


# ---- SIGTERM and SIGHUP (issue 16, item 9): like Ctrl-C ---------------------------------------------

# Loaded at start-up by the command and by each of its workers (PYTHONPATH): in a worker, the unit
# function named by DATAGEN_TEST_HOLD opens its output (a temporary file), says so, then waits to be
# stopped; the command itself runs as it is. A fourth field N lets render units 0..N-1 run as they are.
HOLD_PY = '''
import os
spec = os.environ.get("DATAGEN_TEST_HOLD")
if spec:
    import importlib, multiprocessing, time
    module, name, marks, *first = spec.split(";")
    first = int(first[0]) if first else 0
    mod = importlib.import_module(module)
    real = getattr(mod, name)

    def held(unit):
        if multiprocessing.parent_process() is None or (name == "render_unit" and unit.index < first):
            return real(unit)
        from datagen import storage
        target = (storage.path(unit.out, "views", "views-%06d.tar" % unit.index) if name == "render_unit"
                  else unit[-1])
        with storage.atomic_write(target) as f:
            f.write(b"half a file")
            f.flush()
            open(os.path.join(marks, "started-%d" % os.getpid()), "w").close()
            time.sleep(3600)
    held.__module__, held.__qualname__ = module, name
    setattr(mod, name, held)
    if multiprocessing.parent_process() is None:  # the command: a thread that lets signals in (as
        import threading                          # a library's thread pool may)
        def idle():
            open(os.path.join(marks, "thread-%d-%d" % (os.getpid(), threading.get_native_id())), "w").close()
            time.sleep(3600)
        threading.Thread(target=idle, daemon=True).start()
'''


def _held_run(tmp_path, args, hold: str, preexec_fn=None, ready=lambda: True, first: int = 0):
    """Start the command with a worker that will hold inside a write (render units from `first`
    on); wait until one does and `ready()` holds."""
    hook, marks = tmp_path / "hook", tmp_path / "marks"
    hook.mkdir()
    marks.mkdir()
    (hook / "sitecustomize.py").write_text(HOLD_PY)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(hook), *sys.path]),
           "DATAGEN_TEST_HOLD": f"{hold};{marks};{first}"}
    p = subprocess.Popen(DATAGEN + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                         start_new_session=True, preexec_fn=preexec_fn)
    deadline = time.monotonic() + HANG_GUARD_S
    while not (list(marks.glob("started-*")) and ready()) and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert p.poll() is None and list(marks.glob("started-*")) and ready(), "no worker started its unit"
    return p


def _stopped(p, sig, group: bool):
    try:
        (os.killpg if group else os.kill)(p.pid, sig)  # `kill PID`, or a scheduler's kill of the group
        _, err = p.communicate(timeout=HANG_GUARD_S)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    deadline = time.monotonic() + HANG_GUARD_S
    while live_members(p.pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    return err


def test_ctrl_c_during_render_then_resume(many_panos, tmp_path):
    """Ctrl-C to the whole group once a unit is complete and a worker is half-way through writing
    another's shard: exit 130, one line, no worker left, no temporaries, the lock released, exactly
    the complete unit kept; a rerun resumes it and gives the bytes of an uninterrupted run."""
    args = lambda out, w: ["render", "--panoramas", str(many_panos), "--out", str(out), "--views-per-pano",  # noqa: E731
                           "8", "--size", "64", "--panos-per-shard", "1", "--workers", w]
    ref, out = tmp_path / "ref", tmp_path / "out"
    r = subprocess.run(DATAGEN + args(ref, "1"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    first = out / "parts" / "views-000000.parquet"  # unit 0 runs as it is; its part is its last file
    p = _held_run(tmp_path, args(out, "2"), "datagen.views.render;render_unit", ready=first.exists, first=1)
    assert list(out.rglob("*.tmp-*")), "no worker was writing"
    err = _stopped(p, signal.SIGINT, group=True)  # what Ctrl-C does: the parent and its workers get it
    assert p.returncode == 130, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "interrupted" in err and "rerun" in err
    assert not live_members(p.pid), "a worker outlived the interrupted render"
    assert not list(out.rglob("*.tmp-*")), "temporaries left behind"
    assert not (out / LOCK_NAME).exists()
    assert sorted(q.name for q in (out / "parts").glob("views-*.parquet")) == ["views-000000.parquet"]
    r = subprocess.run(DATAGEN + args(out, "2"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "resumed: 1 of 8" in r.stdout
    assert tree(out) == tree(ref)


def _views_in_row_groups(out: Path, rows: int) -> None:
    """Rewrite views.parquet in row groups of `rows` (same rows): several partition units."""
    import pyarrow.parquet as pq
    t = pq.read_table(out / "views.parquet")
    pq.write_table(t, out / "views.parquet", row_group_size=rows)


@pytest.mark.slow  # ~5 s quiet, ~10 s on a loaded machine
def test_sigterm_during_render_is_like_ctrl_c(many_panos, tmp_path):
    """SIGTERM to the command (its workers busy writing): exit 143, one line, the workers stopped, no
    temporaries, the lock released; a rerun resumes to the bytes of an uninterrupted run."""
    args = lambda out, w: ["render", "--panoramas", str(many_panos), "--out", str(out), "--views-per-pano",  # noqa: E731
                           "8", "--size", "64", "--panos-per-shard", "1", "--workers", w]
    ref, out = tmp_path / "ref", tmp_path / "out"
    r = subprocess.run(DATAGEN + args(ref, "1"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    p = _held_run(tmp_path, args(out, "2"), "datagen.views.render;render_unit")
    assert list(out.rglob("*.tmp-*")), "no worker was writing"
    err = _stopped(p, signal.SIGTERM, group=False)
    assert p.returncode == 143, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "interrupted by SIGTERM" in err and "rerun" in err
    assert not live_members(p.pid), "a worker outlived the stopped render"
    assert not list(out.rglob("*.tmp-*")), "temporaries left behind"
    assert not (out / LOCK_NAME).exists()
    r = subprocess.run(DATAGEN + args(out, "1"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert tree(out) == tree(ref)


@pytest.mark.slow  # ~8 s quiet, ~20 s on a loaded machine
@pytest.mark.parametrize("sig,group", [(signal.SIGTERM, True), (signal.SIGHUP, False)])
def test_sigterm_or_sighup_during_pair_is_like_ctrl_c(tmp_path, sig, group):
    """pair with pairs.work on a scratch folder, stopped while its partition workers write there:
    exit 128 + the signal, one line, the workers stopped, no temporaries (in the scratch folder
    either), the lock released; a rerun gives the uninterrupted bytes."""
    from pair_support import make_views_dir, street
    base = make_views_dir(tmp_path / "base", street(), views_per_pano=12)
    _views_in_row_groups(base, 40)
    ref, d = tmp_path / "ref", tmp_path / "d"
    shutil.copytree(base, ref)
    shutil.copytree(base, d)
    args = lambda d, w: ["pair", str(d), "--pairs-per-pano", "8", "--test-pairs", "10", "--shard-size", "30",  # noqa: E731
                         "--workers", w]  # the bytes do not depend on it: only the stopped run has workers
    from datagen.pairs.stage import pair_dataset
    kw = dict(pairs_per_pano=8, test_pairs=10, shard_size=30, workers=1, progress=False)
    pair_dataset(ref, **kw)
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    (d / "pairs.work").symlink_to(scratch)
    p = _held_run(tmp_path, args(d, "2"), "datagen.pairs.stage;partition")  # the name the stage calls
    assert list(scratch.rglob("*.tmp-*")), "no worker was writing in the scratch folder"
    err = _stopped(p, sig, group)
    assert p.returncode == 128 + sig, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert f"interrupted by {signal.Signals(sig).name}" in err
    assert not live_members(p.pid), "a worker outlived the stopped pair"
    assert not list(d.rglob("*.tmp-*")) and not list(scratch.rglob("*.tmp-*")), "temporaries left behind"
    assert not (d / LOCK_NAME).exists()
    pair_dataset(d, **kw)  # resumes (in this process: the same library function the command calls)
    assert tree(d) == tree(ref) and list(scratch.iterdir()) == []


def test_an_ignored_sighup_stays_ignored(many_panos, tmp_path):
    """Under `nohup` (SIGHUP ignored) a closed terminal does not stop the command: SIGHUP then SIGTERM,
    both pending at once (the kernel delivers SIGHUP first), end it as SIGTERM does."""
    out = tmp_path / "out"
    args = ["render", "--panoramas", str(many_panos), "--out", str(out), "--views-per-pano", "8", "--size", "64",
            "--panos-per-shard", "1", "--workers", "2"]
    p = _held_run(tmp_path, args, "datagen.views.render;render_unit",
                  preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
    try:
        os.kill(p.pid, signal.SIGSTOP)  # hold both pending, then let them in together
        os.kill(p.pid, signal.SIGHUP)
        os.kill(p.pid, signal.SIGTERM)
        os.kill(p.pid, signal.SIGCONT)
        _, err = p.communicate(timeout=HANG_GUARD_S)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 143 and "interrupted by SIGTERM" in err, err


def test_a_signal_another_thread_takes_still_stops_the_command(many_panos, tmp_path):
    """SIGTERM handed by the kernel to a thread other than the main one (kill(2) on that thread's id
    prefers it): CPython runs the handler in the main thread only, which waits on its units; it
    wakes every executor.WAKE_S, so the command still stops as it should instead of waiting for the
    (here endless) unit."""
    out = tmp_path / "out"
    args = ["render", "--panoramas", str(many_panos), "--out", str(out), "--views-per-pano", "8", "--size", "64",
            "--panos-per-shard", "1", "--workers", "2"]
    p = _held_run(tmp_path, args, "datagen.views.render;render_unit")
    try:
        # the command's thread (multiprocessing's resource tracker, started without a parent, has one too)
        tid = int(next((tmp_path / "marks").glob(f"thread-{p.pid}-*")).name.split("-")[2])
        assert tid != p.pid
        os.kill(tid, signal.SIGTERM)
        _, err = p.communicate(timeout=HANG_GUARD_S)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 143 and "interrupted by SIGTERM" in err, err
