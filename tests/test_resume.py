"""Resume: `datagen render` / `datagen pair` killed with SIGKILL at random moments, then rerun,
give a folder byte-identical to an uninterrupted run."""
from __future__ import annotations

import hashlib
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

DATAGEN = [sys.executable, "-c", "from datagen.cli import app; app()"]
KILLS = 3  # per stage


def tree(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


def _run(args, timeout=120) -> float:
    t = time.perf_counter()
    r = subprocess.run(DATAGEN + args, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout + r.stderr
    return time.perf_counter() - t


def _start(args):
    return subprocess.Popen(DATAGEN + args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def _kill(p) -> None:
    os.killpg(p.pid, signal.SIGKILL)  # the command and its worker processes, like a lost machine
    p.wait()


def _kill_at(args, after: float) -> bool:
    """SIGKILL the command `after` s after its start; True if it was still running."""
    p = _start(args)
    try:
        p.wait(timeout=after)
        return False  # finished before the kill
    except subprocess.TimeoutExpired:
        _kill(p)
        return True


def _files(folder: Path) -> int:
    return len(_names([folder]))


def _names(folders: list[Path]) -> set[str]:
    out = set()
    for f in folders:
        try:
            out.update(f"{f.name}/{n}" for n in os.listdir(f))
        except FileNotFoundError:
            pass
    return out


def _kill_when(args, folders: list[Path], k: int) -> bool:
    """SIGKILL the command once `folders` hold k entries it made (new shards, parts or temporaries,
    so often mid-write); entries a previous run left do not count."""
    before = _names(folders)
    p = _start(args)
    deadline = time.monotonic() + 120
    while p.poll() is None and time.monotonic() < deadline:
        if len(_names(folders) - before) >= k:
            _kill(p)
            return True
        time.sleep(0.002)
    if p.poll() is None:
        _kill(p)
    return False


def _render_args(panos, out):
    return ["render", "--panoramas", str(panos), "--out", str(out), "--views-per-pano", "16", "--size", "96",
            "--panos-per-shard", "1", "--workers", "2"]


def _pair_args(out):
    return ["pair", str(out), "--test-pairs", "4", "--shard-size", "6", "--workers", "2"]


def _killed_then_finished(args, duration, folders, n_final, rng) -> int:
    """Kill at random points of progress, then at a random moment; then let it finish.

    Returns how many kills landed while the command was running."""
    landed = 0
    for _ in range(KILLS - 1):
        done = len([n for n in _names(folders) if ".tmp-" not in n])
        left = n_final - done  # final files still to come
        if left >= 2:
            landed += _kill_when(args, folders, rng.randint(1, left - 1))
    landed += _kill_at(args, rng.uniform(0.05, 0.85) * duration)
    _run(args)
    return landed


def test_render_and_pair_survive_kill_9(panos, tmp_path):
    rng = random.Random(1234)
    ref, work = tmp_path / "ref", tmp_path / "work"
    t_render = _run(_render_args(panos, ref))
    t_pair = _run(_pair_args(ref))
    expected = tree(ref)
    view_dirs = [work / "views", work / "parts"]
    n_views = sum(_files(ref / f.name) for f in view_dirs)
    n_pairs = _files(ref / "pairs")
    assert n_views >= 4 and n_pairs >= 4

    assert _killed_then_finished(_render_args(panos, work), t_render, view_dirs, n_views, rng) >= 1
    assert _killed_then_finished(_pair_args(work), t_pair, [work / "pairs"], n_pairs, rng) >= 1
    got = tree(work)
    assert sorted(got) == sorted(expected)  # no stale temporaries, nothing extra or missing
    assert got == expected


def test_rerun_skips_complete_units(panos, tmp_path):
    """A killed run's complete units are kept (not rewritten) and its temporaries are dropped."""
    out = tmp_path / "o"
    _run(_render_args(panos, out))
    shard = out / "views" / "views-000001.tar"
    part = out / "parts" / "views-000001.parquet"
    os.utime(shard, (1, 1))
    (out / "views" / "views-000002.tar").unlink()  # as if killed before unit 2 finished
    (out / "parts" / "views-000002.parquet").unlink()
    (out / "views" / "views-000002.tar.tmp-dead01").write_bytes(b"half a shard")
    r = subprocess.run(DATAGEN + _render_args(panos, out), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "resumed: 2 of 3" in r.stdout
    assert shard.stat().st_mtime == 1  # not rewritten
    assert (out / "views" / "views-000002.tar").exists() and part.exists()
    assert not list(out.rglob("*.tmp-*"))
