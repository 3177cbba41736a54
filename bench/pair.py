"""Pairing benchmark, one core.

(1) Pairing 100,000 synthetic panorama positions along random-walk streets (3-5 m spacing),
    10 views each, --max-translation 10, default pair counts, positions only (no images):
    select_pairs on an in-memory table (goal: under 10 s), then pair_labels (reported too).
(2) Pair-shard writing (datagen.pairs.table.write_pair_shard: read view JPEGs by offset, build the
    tar, write atomically with fsync) vs a plain copy of the same JPEG bytes (read the same byte
    ranges, write them to one file per shard, fsync). Same bytes, same files. Goal: within 2x.

    .venv/bin/python bench/pair.py [--panos 100000] [--views-per-pano 10] [--repeats 3]
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

cv2.setNumThreads(1)
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

from datagen.pairs.labels import pair_labels  # noqa: E402
from streets import streets  # noqa: E402  (bench/streets.py)
from datagen.pairs.select import select_pairs  # noqa: E402
from datagen.shards.manifest import read_views  # noqa: E402
from datagen.pairs.table import build_pairs, shard_columns, write_pair_shard  # noqa: E402

GOAL_SECONDS, GOAL_RATIO = 10.0, 2.0


def views_table(pos, scene, views_per_pano, rng) -> dict:
    P, V = len(pos), views_per_pano
    n = P * V
    heading = rng.uniform(-180, 180, P)
    yaw = rng.uniform(-180, 180, n)
    pano = np.array([f"p{i}" for i in range(P)])
    return {"view_id": np.array([f"p{i}-{k}" for i in range(P) for k in range(V)]),
            "pano_id": np.repeat(pano, V), "scene_id": np.repeat(np.array([f"s{s}" for s in scene]), V),
            "yaw_deg": yaw, "pitch_deg": rng.uniform(-45, 45, n), "roll_deg": np.zeros(n),
            "heading_deg": np.repeat(heading, V), "world_yaw_deg": (np.repeat(heading, V) + yaw + 180) % 360 - 180,
            "east_m": np.repeat(pos[:, 0], V), "north_m": np.repeat(pos[:, 1], V), "up_m": np.repeat(pos[:, 2], V)}


def bench_select(n_panos: int, views_per_pano: int, repeats: int) -> bool:
    rng = np.random.default_rng(0)
    pos, scene = streets(n_panos, rng)
    views = views_table(pos, scene, views_per_pano, rng)
    best_sel = best_all = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        sel = select_pairs(views, max_translation=10.0, seed=0)
        t1 = time.perf_counter()
        lab = pair_labels(views, sel.view1, sel.view2)
        t2 = time.perf_counter()
        best_sel, best_all = min(best_sel, t1 - t0), min(best_all, t2 - t0)
    same = lab["pano1"] == lab["pano2"]
    print(f"(1) {n_panos} panoramas x {views_per_pano} views, --max-translation 10: {len(sel)} pairs "
          f"({same.sum()} same-panorama, {(~same).sum()} cross, max translation {lab['translation_m'].max():.2f} m)")
    print(f"    pairing (select_pairs: neighbours, draws, splits) {best_sel:.2f} s (best of {repeats}); "
          f"goal < {GOAL_SECONDS:.0f} s: {'PASS' if best_sel < GOAL_SECONDS else 'MISS'}")
    print(f"    labels (pair_labels, all {len(sel)} pairs) {best_all - best_sel:.2f} s; "
          f"pairing + labels {best_all:.2f} s ({len(sel) / best_all / 1e6:.2f} M pairs/s)")
    return best_sel < GOAL_SECONDS


def make_view_dir(root: Path, n_panos: int, views_per_pano: int) -> Path:
    """A DIR with real JPEG crops (from the sample panoramas) in view shards, via the test fixture."""
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_pair import PANOS, make_views_dir
    imgs = sorted(PANOS.glob("*.jpg"))
    rows = [{"pano_id": f"p{i:04d}", "path": str(imgs[i % len(imgs)]), "heading_deg": 0.0}
            for i in range(n_panos)]
    return make_views_dir(root, rows, views_per_pano=views_per_pano, size=256, render=True, per_shard=200)


def plain_copy(units, out: Path) -> int:
    """The same JPEG bytes, read with seek/read and written to one file per shard (fsync'd)."""
    total = 0
    for data_dir, rel, cols in units:
        handles = {}
        with open(out / (rel.replace("/", "_") + ".bin"), "wb") as f:
            for k in range(len(cols["pair_id"])):
                for j in "12":
                    s, off, size = str(cols[f"_src{j}"][k]), int(cols[f"_off{j}"][k]), int(cols[f"_size{j}"][k])
                    src = handles.get(s) or handles.setdefault(s, open(os.path.join(data_dir, s), "rb"))
                    src.seek(off)
                    f.write(src.read(size))
                    total += size
            f.flush()
            os.fsync(f.fileno())
        for h in handles.values():
            h.close()
    return total


def bench_write(repeats: int) -> bool:
    tmp = Path(tempfile.mkdtemp(prefix="bench-pair-"))
    try:
        d = make_view_dir(tmp / "d", 30, 40)
        views = read_views(d)
        sel = select_pairs(views, pairs_per_pano=100, test_pairs=0, seed=0)
        rows = build_pairs(views, sel, shard_size=500, seed=0)
        units = []
        for rel in sorted(set(rows["shard"].tolist())):
            units.append((str(d), rel, shard_columns(rows, views, np.flatnonzero(rows["shard"] == rel))))
        img_bytes = sum(int(u[2]["_size1"].sum() + u[2]["_size2"].sum()) for u in units)
        t_ours = t_copy = np.inf
        for _ in range(repeats):
            out = tmp / "copy"
            out.mkdir()
            t0 = time.perf_counter()
            plain_copy(units, out)
            t_copy = min(t_copy, time.perf_counter() - t0)
            shutil.rmtree(out)
            t0 = time.perf_counter()
            for u in units:
                write_pair_shard(u)
            t_ours = min(t_ours, time.perf_counter() - t0)
            shutil.rmtree(d / "pairs")
        mb = img_bytes / 1e6
        ratio = t_ours / t_copy
        print(f"(2) {len(rows['pair_id'])} pairs, {len(units)} shards, {mb:.0f} MB of JPEG bytes "
              f"(best of {repeats}):")
        print(f"    pair shards {mb / t_ours:.0f} MB/s, plain copy {mb / t_copy:.0f} MB/s, ratio {ratio:.2f}x; "
              f"goal within {GOAL_RATIO:.0f}x: {'PASS' if ratio <= GOAL_RATIO else 'MISS'}")
        return ratio <= GOAL_RATIO
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--panos", type=int, default=100_000)
    ap.add_argument("--views-per-pano", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores (bench pinned to 1), "
          f"python {platform.python_version()}, numpy {np.__version__}")
    bench_select(a.panos, a.views_per_pano, a.repeats)
    bench_write(a.repeats)


if __name__ == "__main__":
    main()
