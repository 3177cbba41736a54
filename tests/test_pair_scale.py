"""The pair stage out of core: units and buckets never change the pairs; bounded memory.

Views tables here are written straight to views.parquet (no images) and paired with
store="index"; the shard store's bytes are checked on the rendered fixture of test_pair.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from datagen import DatagenError
from datagen.pairs import units, pair_views
from datagen.pairs.stage import pair_dataset
from datagen.pairs.work import WORK_DIR, work_folder
from datagen.shards import manifest
from pair_support import KW, SMALL, copy_dir, load_pairs, parquet_bytes, street_views, views_table, write_views_dir

ROOT = Path(__file__).resolve().parents[1]


def _count_calls(monkeypatch, name):
    """Count the calls of a unit function (the stage runs units in process with one worker)."""
    calls = []
    real = getattr(units, name)
    monkeypatch.setattr(f"datagen.pairs.stage.{name}", lambda unit: calls.append(1) or real(unit))
    return calls


@pytest.mark.parametrize("mix", ["natural", "large=0.5,small=0.3,none=0.2"])
def test_units_and_buckets_never_change_the_pairs(tmp_path, streets_dir, monkeypatch, mix):
    kw = dict(KW, overlap_mix=mix)
    one = copy_dir(streets_dir, tmp_path / "one")
    pair_dataset(one, workers=1, unit_views=10 ** 9, bucket_pairs=10 ** 9, **kw)
    many = copy_dir(streets_dir, tmp_path / "many")
    draws, shuffles = _count_calls(monkeypatch, "draw"), _count_calls(monkeypatch, "shuffle")
    pair_dataset(many, workers=1, **SMALL, **kw)
    assert len(draws) >= 8 and len(shuffles) >= 8  # really split up
    monkeypatch.undo()
    if mix != "natural":  # 2 workers on the natural mix: test_shard_store_bytes_do_not_depend_on_units
        two = copy_dir(streets_dir, tmp_path / "two")
        pair_dataset(two, workers=2, **SMALL, **kw)
        assert parquet_bytes(many) == parquet_bytes(two)
    a, b = pq.read_table(one / "pairs.parquet"), pq.read_table(many / "pairs.parquet")
    assert a.num_rows > 4000 and a.equals(b)
    assert not (many / WORK_DIR).exists()
    # in memory (one unit, one bucket, in this process): the same rows in the same order
    run = manifest.read_dataset(one)["pair"]["run"]
    mem = pair_views(views_table(one), run=run, **{k: v for k, v in kw.items() if k not in ("store", "progress")})
    assert mem.table.equals(a.replace_schema_metadata(None))
    assert mem.counts == manifest.read_dataset(one)["pair"]["counts"]
    # index store: each view's JPEG location, no tars
    row = a.slice(0, 1).to_pylist()[0]
    v = {r["view_id"]: r for r in pq.read_table(one / "views.parquet").to_pylist()}[row["view1"]]
    assert (row["view1_shard"], row["view1_offset"], row["view1_size"]) == (v["shard"], v["offset"], v["size"])
    assert not (one / "pairs").exists()


def _neighbours(pos, split, lo, hi):
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    i, j = np.nonzero(np.triu((d >= lo) & (d <= hi) & (split[:, None] == split[None]), 1))
    return {frozenset(p) for p in zip(i.tolist(), j.tolist())}


def test_statistics_across_cells(tmp_path, streets_dir):
    d = copy_dir(streets_dir, tmp_path / "d")
    s = pair_dataset(d, workers=1, **SMALL, **KW)
    t = pq.read_table(d / "pairs.parquet").to_pydict()
    views = pq.read_table(d / "views.parquet").to_pydict()
    pano_of = dict(zip(views["view_id"], views["pano_id"]))
    panos = sorted(set(views["pano_id"]))
    idx = {p: i for i, p in enumerate(panos)}
    pos = np.zeros((len(panos), 3))
    for p, e, n, u in zip(views["pano_id"], views["east_m"], views["north_m"], views["up_m"]):
        pos[idx[p]] = (e, n, u)
    keys = [frozenset(x) for x in zip(t["view1"], t["view2"])]
    assert len(set(keys)) == len(keys)  # no pair twice, in either order, across cells and buckets
    # the split: exact --test-pairs, no scene and no panorama on both sides
    assert sum(x == "test" for x in t["split"]) == KW["test_pairs"]
    split_of = {}
    for sc1, sc2, p1, p2, sp in zip(t["scene1"], t["scene2"], t["pano1"], t["pano2"], t["split"]):
        for k in (sc1, sc2, p1, p2):
            assert split_of.setdefault(k, sp) == sp
    # same-panorama pairs: exactly pairs_per_pano per training panorama
    scene_of = dict(zip(views["pano_id"], views["scene_id"]))
    assert s.test_scenes and set(s.test_scenes) < set(scene_of.values())
    held = np.array([scene_of[p] in s.test_scenes for p in panos])
    train = [p for p, h in zip(panos, held) if not h]
    same = {}
    for p1, p2, sp in zip(t["pano1"], t["pano2"], t["split"]):
        if p1 == p2 and sp == "train":
            same[p1] = same.get(p1, 0) + 1
    assert set(same.values()) == {KW["pairs_per_pano"]} and len(same) == len(train)
    # cross pairs: every neighbour pair of training panoramas in range gets some, none out of range
    cross = [(idx[p1], idx[p2]) for p1, p2 in zip(t["pano1"], t["pano2"]) if p1 != p2]
    cross_split = [sp for p1, p2, sp in zip(t["pano1"], t["pano2"], t["split"]) if p1 != p2]
    dist = np.array([np.linalg.norm(pos[i] - pos[j]) for i, j in cross])
    assert dist.min() >= KW["min_translation"] - 1e-9 and dist.max() <= KW["max_translation"] + 1e-9
    split_arr = held
    oracle = {e for e in _neighbours(pos, split_arr, KW["min_translation"], KW["max_translation"])
              if not split_arr[next(iter(e))]}
    got = {frozenset(c) for c, sp in zip(cross, cross_split) if sp == "train"}
    assert got == oracle and len(oracle) > 500
    # each training panorama takes part in ~cross_pairs_per_pano cross pairs (quotas spread over neighbours)
    part = np.zeros(len(panos))
    for (i, j), sp in zip(cross, cross_split):
        if sp == "train":
            part[i] += 1
            part[j] += 1
    has = np.array([any(i in e for e in oracle) for i in range(len(panos))]) & ~split_arr
    assert abs(part[has].mean() / KW["cross_pairs_per_pano"] - 1) < 0.05
    assert s.pairs == len(keys)
    assert all(pano_of[v] == p for v, p in zip(t["view1"], t["pano1"]))


def test_resume_skips_complete_units_and_drops_temporaries(tmp_path, streets_dir, monkeypatch):
    kw = dict(KW, overlap_mix="balanced")  # a resumed mix keeps the cuts it planned
    ref = copy_dir(streets_dir, tmp_path / "ref")
    pair_dataset(ref, workers=1, **SMALL, **kw)
    d = copy_dir(streets_dir, tmp_path / "d")
    real = units.shuffle
    done = []

    def killed(unit):
        if len(done) == 3:
            raise KeyboardInterrupt  # as if killed in the fourth bucket
        done.append(1)
        return real(unit)

    monkeypatch.setattr("datagen.pairs.stage.shuffle", killed)
    with pytest.raises(KeyboardInterrupt):
        pair_dataset(d, workers=1, **SMALL, **kw)
    monkeypatch.undo()
    work = Path(work_folder(d))
    assert len(list((work / "runs").glob("*.arrow"))) == 3
    stale = work / "buckets" / "unit-000000.arrow.tmp-killed"
    stale.write_bytes(b"half")
    draws, shuffles = _count_calls(monkeypatch, "draw"), _count_calls(monkeypatch, "shuffle")
    pair_dataset(d, workers=1, **SMALL, **kw)
    assert draws == [] and len(shuffles) >= 5  # the complete units were skipped
    assert parquet_bytes(d) == parquet_bytes(ref)
    assert not (d / WORK_DIR).exists()
    # another plan's work folder is never reused
    monkeypatch.undo()
    (work / "runs").mkdir(parents=True)
    manifest.write_json(work / "plan.json", {"params": "another"})
    (work / "runs" / "bucket-000000.arrow").write_bytes(b"not this plan")
    pair_dataset(d, workers=1, overwrite=True, **SMALL, **dict(kw, seed=4))
    assert not (d / WORK_DIR).exists()


def test_shard_store_bytes_do_not_depend_on_units(tmp_path, street_dir):
    kw = dict(max_translation=10, pairs_per_pano=8, cross_pairs_per_pano=8, test_pairs=30, shard_size=40,
              progress=False, seed=5)
    a, b = copy_dir(street_dir, tmp_path / "a"), copy_dir(street_dir, tmp_path / "b")
    pair_dataset(a, workers=1, **kw)
    pair_dataset(b, workers=2, unit_views=30, bucket_pairs=100, **kw)
    files = sorted(p.relative_to(a) for p in (a / "pairs").iterdir())
    assert len(files) > 3 and files == sorted(p.relative_to(b) for p in (b / "pairs").iterdir())
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert parquet_bytes(a) == parquet_bytes(b)
    assert load_pairs(a) == load_pairs(b)


def test_ray_gives_the_same_bytes(tmp_path, streets_dir, ray_session):
    a, b = copy_dir(streets_dir, tmp_path / "a"), copy_dir(streets_dir, tmp_path / "b")
    kw = dict(KW, overlap_mix="large=0.5,small=0.3,none=0.2")  # the mix's cuts: the most work split up
    pair_dataset(a, workers=1, **SMALL, **kw)
    pair_dataset(b, workers=2, executor="ray", **SMALL, **kw)
    assert parquet_bytes(a) == parquet_bytes(b)


def test_bad_store_is_refused(tmp_path, streets_dir):
    with pytest.raises(DatagenError, match="--store 'tars'"):
        pair_dataset(copy_dir(streets_dir, tmp_path / "d"), **dict(KW, store="tars"))


MEMORY_SCRIPT = """
import resource, sys
limit = int(sys.argv[2])
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
from datagen.pairs.stage import pair_dataset
if sys.argv[4] == "leak":  # the negative control: every label row made is kept, the whole table in one process
    from datagen.pairs.labels import Labeller
    kept, batch = [], Labeller.batch
    Labeller.batch = lambda self, c, w0, w1: kept.append(batch(self, c, w0, w1)) or kept[-1]
s = pair_dataset(sys.argv[1], max_translation=10.0, store="index", workers=1, progress=False,
                 unit_views=int(sys.argv[3]), bucket_pairs=50_000)
# VmHWM, not ru_maxrss: Linux carries ru_maxrss over exec from the parent (a big pytest process)
status = {line.split(":")[0]: int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("Vm")}
print(s.pairs, status["VmHWM"], status["VmPeak"])
"""
AS_LIMIT = 640 * 2 ** 20


def _pair_limited(tmp_path, keep_labels: bool) -> subprocess.CompletedProcess:
    """Pair 2,000 panoramas x 10 views (~172K pairs) in units of 5,000 views under RLIMIT_AS."""
    d = write_views_dir(tmp_path / "d", street_views(2000, 10, n_streets=10))
    # RLIMIT_AS counts address space reserved, not used: the driver runs here with the allocator
    # settings the stage gives its workers (mimalloc and per-thread arenas reserve far more)
    from datagen.pairs.work import UNIT_ENV
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", **UNIT_ENV)
    return subprocess.run([sys.executable, "-c", MEMORY_SCRIPT, str(d), str(AS_LIMIT), "5000",
                           "leak" if keep_labels else "units"], env=env, capture_output=True, text=True, timeout=120)


def test_pair_stage_runs_under_a_memory_limit(tmp_path):
    """The units fit under RLIMIT_AS 640 MiB; the same stage keeping every label row does not.

    Measured (2-core dev VM, no limit set; MiB; label rows with the views' cameras): importing
    datagen.pairs.stage peaks at VmHWM 105, VmPeak 394 (address space: what RLIMIT_AS counts); the
    units at VmHWM 250-257, VmPeak 589-596; the negative control (every label row kept, what the
    in-memory stage held) at VmHWM 352, VmPeak 691. 640 MiB leaves the units 44 MiB and puts the
    leak 51 MiB over.
    """
    out = _pair_limited(tmp_path, keep_labels=False)
    assert out.returncode == 0, out.stderr[-3000:]
    pairs, hwm_kib, peak_kib = map(int, out.stdout.split())
    # 24 MiB kept (3x the 7 MiB spread measured): units grown towards the limit fail here, not by chance later
    assert pairs > 150_000 and peak_kib * 1024 < AS_LIMIT - 24 * 2 ** 20 and hwm_kib < peak_kib


def test_memory_limit_stops_a_stage_that_keeps_every_label_row(tmp_path):
    """The negative control: the limit is low enough that the whole label table in one process fails."""
    out = _pair_limited(tmp_path, keep_labels=True)
    # out of address space: MemoryError from numpy/Arrow, ENOMEM from mmap of a work file, or the
    # LZ4 codec's own allocation failure (seen when the limit is hit inside a parquet write)
    oom = any(s in out.stderr for s in ("MemoryError", "Cannot allocate memory", "ERROR_allocation_failed"))
    assert out.returncode != 0 and oom, (out.returncode, out.stdout, out.stderr[-3000:])
