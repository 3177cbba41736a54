"""A full disk is one line (exit 2), never a traceback, and leaves nothing half-written (issue 16, item 10).

The lock file's write is checked everywhere (a patched os.pwrite, no privileges). The whole commands
run on a real full disk too: a small tmpfs mounted in a user and mount namespace of their own
(`unshare -Urm`, no root needed where the kernel allows unprivileged user namespaces; skipped, with
the reason, where it does not), filled to leave a given number of bytes free, so that `render` and
`pair` fail at different writes (the lock, shards written by workers, work files, pairs.parquet);
each time a rerun after space is freed gives the bytes of a run that never failed.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from datagen.pairs.stage import pair_dataset
from datagen.storage import LOCK_NAME
from datagen.views.render import render_dataset

from pair_support import make_views_dir, street

DATAGEN = [sys.executable, "-m", "datagen"]
FULL_AT_THE_LOCK = """
import errno, os
def full(*a, **k):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
os.pwrite = full  # only the lock file is written with pwrite
from datagen.cli import app
app()
"""


def test_full_disk_at_the_lock_write_is_one_line(tmp_path):
    out = tmp_path / "new" / "out"
    r = subprocess.run([sys.executable, "-c", FULL_AT_THE_LOCK, "render", "--out", str(out), "--views-per-pano", "2",
                        "--size", "32", "--workers", "1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{out / LOCK_NAME}: cannot write the lock file: No space left on device" in lines[0]
    assert not (tmp_path / "new").exists()  # the folders it made are gone again


def test_a_full_disk_error_from_anywhere_is_one_line(monkeypatch, tmp_path):
    """A full disk raised from code that does not turn it into a DatagenError itself (a library, a
    write outside storage): the command line still prints one line naming the file, exit 2. Other
    OSErrors are not hidden."""
    import errno
    from typer.testing import CliRunner
    from datagen.cli import app
    from datagen.pairs import stage

    for code, name in ((errno.ENOSPC, "ENOSPC"), (errno.EDQUOT, "EDQUOT")):
        def full(*a, **k):
            raise OSError(code, os.strerror(code), str(tmp_path / "somewhere.bin"))
        monkeypatch.setattr(stage, "pair_dataset", full)
        res = CliRunner().invoke(app, ["pair", str(tmp_path)])
        assert res.exit_code == 2, (name, res.output)
        assert res.output.strip() == f"error: {tmp_path / 'somewhere.bin'}: cannot write: {os.strerror(code)}"

    def broken(*a, **k):
        raise OSError(errno.EIO, os.strerror(errno.EIO))
    monkeypatch.setattr(stage, "pair_dataset", broken)
    res = CliRunner().invoke(app, ["pair", str(tmp_path)])
    assert res.exit_code == 1 and isinstance(res.exception, OSError)


def tree(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


# Runs inside the namespace: mounts the tmpfs, then for each case copies the input there, fills the
# disk to leave `free` bytes, runs the command, records what it printed and left, frees the space and
# reruns it (in this process, through the library function the command calls: no start-up cost).
DRIVER = r"""
import hashlib, json, os, shutil, subprocess, sys
from pathlib import Path
mnt, cases = Path(sys.argv[1]), json.loads(sys.argv[2])
subprocess.run(["mount", "-t", "tmpfs", "-o", "size=%d" % cases["size"], "tmpfs", str(mnt)], check=True)
def tree(d):
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}
out = []
for case in cases["cases"]:
    work = mnt / "ds"
    if case["input"]:
        shutil.copytree(case["input"], work)
    before = tree(work) if work.exists() else {}
    st = os.statvfs(mnt)
    room = st.f_bavail * st.f_frsize - case["free"]
    with open(mnt / "filler", "wb") as f:
        while room > 0:
            room -= f.write(b"\0" * min(room, 1 << 20))
    args = [a.replace("{ds}", str(work)) for a in case["args"]]
    r = subprocess.run([sys.executable, "-m", "datagen", *args], capture_output=True, text=True)
    left = sorted(str(p.relative_to(mnt)) for p in mnt.rglob("*") if p.is_file() and p.name != "filler")
    before.pop("dataset.json", None)  # pair records its stage there (status "writing" first)
    kept = {k: v for k, v in (tree(work) if work.exists() else {}).items() if k in before}
    os.unlink(mnt / "filler")
    if case["input"]:
        from datagen.pairs.stage import pair_dataset
        pair_dataset(work, **case["rerun"])
    else:
        from datagen.views.render import render_dataset
        render_dataset(None, work, **case["rerun"])
    out.append({"rc": r.returncode, "err": r.stderr, "left": left, "kept": kept == before,
                "tree": tree(work) if work.exists() else {}})
    shutil.rmtree(work, ignore_errors=True)
print(json.dumps(out))
"""


def _namespaces_work() -> str:
    """Why a tmpfs cannot be mounted in a namespace of our own here, or ''."""
    if not shutil.which("unshare") or not shutil.which("mount"):
        return "no unshare or mount command"
    try:
        r = subprocess.run(["unshare", "-Urm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt || exit 3"],
                           capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"unshare failed: {e}"
    return "" if r.returncode == 0 else f"no unprivileged user and mount namespaces here ({r.stderr.strip()})"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """A small rendered dataset (the pair input), and the reference outputs of render and pair."""
    why = _namespaces_work()
    if why:
        pytest.skip(f"a real full disk needs a private tmpfs: {why}")
    root = tmp_path_factory.mktemp("full")
    views = make_views_dir(root / "views", street(), views_per_pano=12)
    ref_pair = root / "ref-pair"
    shutil.copytree(views, ref_pair)
    pair_dataset(ref_pair, pairs_per_pano=8, test_pairs=10, shard_size=30, workers=1, progress=False)
    ref_render = root / "ref-render"
    render_dataset(None, ref_render, views_per_pano=4, size=48, panos_per_shard=1, workers=1, progress=False)
    return views, ref_pair, ref_render


def _run_full(tmp_path, size, cases):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    r = subprocess.run(["unshare", "-Urm", sys.executable, "-c", DRIVER, str(mnt), json.dumps({"size": size, "cases": cases})],
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


PAIR_KW = dict(pairs_per_pano=8, test_pairs=10, shard_size=30, workers=1, progress=False)
RENDER_KW = dict(views_per_pano=4, size=48, panos_per_shard=1, workers=1, progress=False)


@pytest.mark.slow  # 8 runs of render and pair on a full disk, 15-30 s
def test_full_disk_anywhere_is_one_line_and_resumable(inputs, tmp_path):
    """Render (one and two workers) and pair with 0 to 1.3x the room their outputs take: each stops
    with one line naming the file it could not write, leaves no temporary and no lock, and a rerun
    once there is room gives the bytes of a run that never failed."""
    views, ref_pair, ref_render = inputs
    pair_args = ["pair", "{ds}", "--pairs-per-pano", "8", "--test-pairs", "10", "--shard-size", "30", "--workers", "1"]
    render_args = ["render", "--out", "{ds}", "--views-per-pano", "4", "--size", "48", "--panos-per-shard", "1"]
    pair_out = sum(os.path.getsize(ref_pair / k) for k in tree(ref_pair) if k.startswith("pairs"))
    render_out = sum(os.path.getsize(ref_render / k) for k in tree(ref_render))
    cases = [{"input": None, "free": 0, "args": render_args + ["--workers", "1"], "rerun": RENDER_KW},
             {"input": None, "free": render_out // 3, "args": render_args + ["--workers", "2"], "rerun": RENDER_KW}]
    cases += [{"input": str(views), "free": int(pair_out * f), "args": pair_args, "rerun": PAIR_KW}
              for f in (0.01, 0.03, 0.07, 0.5, 1.22, 1.29)]
    got = _run_full(tmp_path, 8 << 20, cases)
    failed_at = []
    for case, r in zip(cases, got):
        lines = r["err"].strip().splitlines()
        if r["rc"] == 0 and case["free"] > pair_out:  # room enough after all (pages, work removed)
            continue
        assert r["rc"] == 2, (case, r["err"])
        assert len(lines) == 1 and "No space left on device" in lines[0], (case, r["err"])
        failed_at.append(lines[0].split(": ")[1].split("/ds/", 1)[-1])
        assert not [p for p in r["left"] if ".tmp-" in p or p.endswith(LOCK_NAME)], (case, r["left"])
        assert r["kept"], ("an input changed", case)
        want = tree(ref_render if case["input"] is None else ref_pair)
        if case["input"] is None:  # dataset.json names the output folder: compare the data files
            want = {k: v for k, v in want.items() if k != "dataset.json"}
            r["tree"] = {k: v for k, v in r["tree"].items() if k != "dataset.json"}
        assert r["tree"] == want, case
    kinds = {p.split("/")[-2] if "pairs.work" in p else p.rsplit("-", 1)[0] for p in failed_at}
    assert len(kinds) >= 5, failed_at  # the lock, view shards, work files, pair shards, manifests...
