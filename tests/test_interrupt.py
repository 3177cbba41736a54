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
from scale_support import PANORAMAS
from test_executor import live_members

DATAGEN = [sys.executable, "-m", "datagen"]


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


def _args(panos, out):
    return ["render", "--panoramas", str(panos), "--out", str(out), "--views-per-pano", "60",
            "--size", "96", "--panos-per-shard", "1", "--workers", "2"]


@pytest.mark.slow  # three renders: ~6 s quiet, ~14 s on a loaded machine
def test_ctrl_c_during_render_then_resume(many_panos, tmp_path):
    ref, out = tmp_path / "ref", tmp_path / "out"
    r = subprocess.run(DATAGEN + _args(many_panos, ref), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr

    p = subprocess.Popen(DATAGEN + _args(many_panos, out), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True)  # a group of its own, as a terminal's job
    try:
        first = out / "parts" / "views-000000.parquet"  # a unit's last file: one unit is complete
        deadline = time.monotonic() + 120
        while not first.exists() and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        assert p.poll() is None, "finished before the interrupt"
        os.killpg(p.pid, signal.SIGINT)  # what Ctrl-C does: the parent and its workers get it
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "interrupted" in err and "rerun" in err
    deadline = time.monotonic() + 5
    while live_members(p.pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not live_members(p.pid), "a worker outlived the interrupted render"
    assert not list(out.rglob("*.tmp-*")), "temporaries left behind"
    assert not (out / LOCK_NAME).exists()
    kept = len(list((out / "parts").glob("views-*.parquet")))  # a unit's last file
    assert 1 <= kept < 8

    r = subprocess.run(DATAGEN + _args(many_panos, out), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"resumed: {kept} of 8" in r.stdout
    assert tree(out) == tree(ref)
