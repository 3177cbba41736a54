"""One writer per output folder: a second render/pair/synth/export into a folder in use stops at
once naming the holder; a killed holder's lock is taken over; the lock never stays behind."""
from __future__ import annotations

import datetime
import json
import os
import signal
import socket
import subprocess
import sys
import time
import warnings

import pytest
from typer.testing import CliRunner

from datagen import DatagenError, storage
from datagen.cli import app
from datagen.runtime.locks import STALE_LOCK_HOURS, output_lock
from datagen.storage import LOCK_NAME
from datagen.views.render import render_dataset

HOLD = """
import sys, time
from datagen.runtime.locks import output_lock
with output_lock(sys.argv[1], command=sys.argv[2]):
    print("held", flush=True)
    time.sleep(120)
"""


def _holder(folder, command="render"):
    """A separate process holding the lock of `folder` until killed."""
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(folder), command], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline() == "held\n"
    return p


def _render(panos, out, **kw):
    return render_dataset(panos, out, views_per_pano=2, size=32, workers=1, progress=False, **kw)


def test_second_writer_is_refused_then_takes_over_a_killed_holder(panos, tmp_path):
    out = tmp_path / "o"
    p = _holder(out)
    try:
        who = f"pid {p.pid}@{socket.gethostname()}"
        with pytest.raises(DatagenError, match=rf"{out}: in use by datagen render \({who}, since "):
            _render(panos, out)
        assert sorted(os.listdir(out)) == [LOCK_NAME]  # the refused run wrote nothing
        r = CliRunner().invoke(app, ["pair", str(out)])  # every writer of the folder waits its turn
        assert r.exit_code == 2 and who in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.output
    finally:
        p.send_signal(signal.SIGKILL)  # a lost machine: its lock file stays, its flock does not
        p.wait()
    assert (out / LOCK_NAME).exists()
    _render(panos, out)
    assert not (out / LOCK_NAME).exists()  # removed at exit: the folder holds the dataset only
    assert (out / "views.parquet").exists()


def test_two_concurrent_renders_one_wins(panos, tmp_path):
    """Two real processes start together into one folder with different seeds: one renders,
    the other stops at once naming it; the folder is the winner's, whole."""
    out = tmp_path / "o"
    args = ["render", "--panoramas", str(panos), "--out", str(out), "--views-per-pano", "150", "--size", "64",
            "--workers", "1"]
    runs = [subprocess.Popen([sys.executable, "-m", "datagen", *args, "--seed", str(s)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True) for s in (1, 2)]
    results = [(p.wait(timeout=300), *p.communicate()) for p in runs]
    assert sorted(r[0] for r in results) == [0, 2], results
    (_, _, err), = [r for r in results if r[0] == 2]
    winner = runs[[r[0] for r in results].index(0)]
    # Usually the second stops at the lock; on a loaded machine the first may be done before the second
    # starts, and then the finished dataset refuses it. Either way: one line, and nothing mixed.
    # (The lock itself is tested deterministically by test_every_writer_takes_the_lock.)
    assert len(err.strip().splitlines()) == 1, err
    assert (f"in use by datagen render (pid {winner.pid}@" in err
            or "output folder holds a different dataset" in err), err
    seed = json.loads((out / "dataset.json").read_text())["render"]["params"]["seed"]
    assert seed == (1, 2)[runs.index(winner)]
    r = CliRunner().invoke(app, ["verify", str(out)])
    assert r.exit_code == 0, r.output
    assert not (out / LOCK_NAME).exists()


@pytest.mark.parametrize("command", ["render", "pair", "synth", "export"])
def test_every_writer_takes_the_lock(command, tmp_path):
    out = tmp_path / "o"
    args = {"render": ["render", "--out", out], "pair": ["pair", out], "synth": ["synth", "--out", out],
            "export": ["export", "extremerotation", tmp_path / "data", "--dest", out]}[command]
    p = _holder(out, "render")
    try:
        r = CliRunner().invoke(app, [str(a) for a in args])
    finally:
        p.kill()
        p.wait()
    assert r.exit_code == 2 and f"in use by datagen render (pid {p.pid}@" in r.stderr, r.output
    assert len(r.stderr.strip().splitlines()) == 1


def test_same_process_cannot_write_twice(tmp_path):
    with output_lock(tmp_path, command="synth"):
        with pytest.raises(DatagenError, match=rf"in use by datagen synth \(pid {os.getpid()}@"):
            with output_lock(tmp_path, command="export"):
                pass
    with output_lock(tmp_path, command="export"):  # released: free again
        pass
    assert os.listdir(tmp_path) == []


def test_failed_start_leaves_no_folder(tmp_path):
    out = tmp_path / "new" / "o"
    with pytest.raises(DatagenError, match="seed -1"):
        render_dataset(None, out, seed=-1)
    assert not (tmp_path / "new").exists()


def test_bad_paths(tmp_path):
    with pytest.raises(DatagenError, match="an empty path is not allowed"):
        with output_lock("  ", command="render"):
            pass
    (tmp_path / "f").write_text("x")
    with pytest.raises(DatagenError, match="exists and is not a folder"):
        with output_lock(tmp_path / "f", command="render"):
            pass


def test_interrupt_removes_temporaries_of_stopped_workers(tmp_path):
    (tmp_path / "views").mkdir()
    kept = tmp_path / "views" / "views-000000.tar"
    kept.write_bytes(b"complete")
    with pytest.raises(KeyboardInterrupt):
        with output_lock(tmp_path, command="render"):
            (tmp_path / "views" / "views-000001.tar.tmp-abc123").write_bytes(b"half")
            (tmp_path / "dataset.json.tmp-x").write_bytes(b"half")
            raise KeyboardInterrupt
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == ["views", "views/views-000000.tar"]


def test_verify_is_not_disturbed_by_a_held_lock(panos, tmp_path):
    out = tmp_path / "o"
    _render(panos, out)
    r = CliRunner().invoke(app, ["pair", str(out), "--test-pairs", "2", "--workers", "1"])
    assert r.exit_code == 0, r.output
    with output_lock(out, command="pair"):
        assert (out / LOCK_NAME).exists()
        r = CliRunner().invoke(app, ["verify", str(out)])
        assert r.exit_code == 0, r.output


# ---- object storage ------------------------------------------------------------------------------

def _lock_object(url, **holder):
    storage.write_bytes(storage.join(url, LOCK_NAME), json.dumps(holder).encode())


def _ago(hours: float) -> str:
    t = datetime.datetime.now(datetime.timezone.utc) - datetime.timedelta(hours=hours)
    return t.isoformat(timespec="seconds")


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.mark.parametrize("store", ["memory", "s3"])
def test_remote_lock(store, request):
    url = (request.getfixturevalue("bucket") if store == "s3" else "memory://locks") + f"/t-{store}"
    lock = storage.join(url, LOCK_NAME)
    with output_lock(url, command="pair"):
        holder = json.loads(storage.read_bytes(lock))
        assert (holder["pid"], holder["command"]) == (os.getpid(), "pair")
        with pytest.raises(DatagenError, match=rf"in use by datagen pair \(pid {os.getpid()}@.*remove {lock}"):
            with output_lock(url, command="render"):
                pass
    assert not storage.exists(lock)


def test_remote_lock_takeover(tmp_path):
    url = "memory://takeover"
    host = socket.gethostname()
    _lock_object(url, pid=os.getpid(), host="elsewhere", command="render", started=_ago(1))
    with pytest.raises(DatagenError, match=r"in use by datagen render \(pid \d+@elsewhere"):
        with output_lock(url, command="render"):
            pass  # a live holder on another machine: refused

    for why, holder in [("is gone", dict(pid=_dead_pid(), host=host, started=_ago(0))),
                        (f"more than {STALE_LOCK_HOURS} h", dict(pid=1, host="elsewhere",
                                                                   started=_ago(STALE_LOCK_HOURS + 1)))]:
        _lock_object(url, command="render", **holder)
        with pytest.warns(RuntimeWarning, match=f"taking over the lock of datagen render.*{why}"):
            with output_lock(url, command="synth"):
                assert json.loads(storage.read_bytes(storage.join(url, LOCK_NAME)))["command"] == "synth"
        assert not storage.exists(storage.join(url, LOCK_NAME))

    storage.write_bytes(storage.join(url, LOCK_NAME), b"not json")  # never deleted unasked
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(DatagenError, match="in use by another process"):
            with output_lock(url, command="render"):
                pass
    assert storage.read_bytes(storage.join(url, LOCK_NAME)) == b"not json"


def test_exclusive_create(tmp_path):
    for base in (str(tmp_path), "memory://excl"):
        p = storage.join(base, "x")
        storage.create_exclusive(p, b"1")
        with pytest.raises(FileExistsError):
            storage.create_exclusive(p, b"2")
        assert storage.read_bytes(p) == b"1"


def test_holder_is_named_at_once(tmp_path):
    """The refusal is immediate (no waiting on the holder)."""
    p = _holder(tmp_path, "synth")
    try:
        t = time.monotonic()
        with pytest.raises(DatagenError, match=f"pid {p.pid}@"):
            with output_lock(tmp_path, command="render"):
                pass
        assert time.monotonic() - t < 1
    finally:
        p.kill()
        p.wait()


def test_lock_of_a_file_its_holder_just_removed_is_no_lock(tmp_path, monkeypatch):
    """A holder ends (unlinks, then unlocks) between our open and our flock: we locked a file no
    one else sees, so the lock is taken again on the file now at the path."""
    import fcntl

    real, calls = fcntl.flock, []

    def flock_after_the_holder_left(fd, op):
        if not calls:
            os.unlink(tmp_path / LOCK_NAME)  # the holder's exit, just before our flock,
            (tmp_path / LOCK_NAME).touch()  # and a third run opening a new lock file
        calls.append(fd)
        return real(fd, op)

    monkeypatch.setattr(fcntl, "flock", flock_after_the_holder_left)
    with output_lock(tmp_path, command="render"):
        assert len(calls) == 2
        assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == os.getpid()


def test_file_system_without_flock_warns_and_writes(tmp_path, monkeypatch):
    import errno
    import fcntl

    def no_flock(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_flock)
    with pytest.warns(RuntimeWarning, match="cannot lock files .*would mix"):
        with output_lock(tmp_path, command="render"):
            assert (tmp_path / LOCK_NAME).exists()
    assert not (tmp_path / LOCK_NAME).exists()


def test_a_holder_still_writing_itself_is_named(tmp_path):
    """The lock file is locked but still empty (its holder between flock and write): the refusal
    waits for the holder's record and names it, rather than 'another process'."""
    import fcntl
    import threading
    out = tmp_path / "o"
    out.mkdir()
    fd = os.open(out / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o666)
    fcntl.flock(fd, fcntl.LOCK_EX)
    record = json.dumps({"pid": 4242, "host": "elsewhere", "command": "render", "started": "now"}).encode()
    writer = threading.Timer(0.1, lambda: os.pwrite(fd, record, 0))
    writer.start()
    try:
        with pytest.raises(DatagenError, match=r"in use by datagen render \(pid 4242@elsewhere"):
            with output_lock(out, command="pair"):
                pass
    finally:
        writer.join()
        os.close(fd)
