"""Pairing benchmark, one core.

(1) Pairing 100,000 synthetic panorama positions along random-walk streets (3-5 m spacing),
    10 views each, --max-translation 10, default pair counts, positions only (no images):
    datagen.pairs.pair_views on an in-memory table (the stage's draw, labels, cuts and shuffle run
    as one unit in this process; every label computed). Goal: under 10 s.
(2) Pair-shard writing (datagen.pairs.outputs.write_pair_shard: read view JPEGs by offset, build the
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

import pyarrow as pa  # noqa: E402
import pyarrow.compute as pc  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from datagen.pairs import pair_views  # noqa: E402
from datagen.pairs.outputs import write_pair_shard  # noqa: E402
from datagen.shards.layout import VIEW_COLUMNS, VIEW_SCHEMA  # noqa: E402
from streets import streets  # noqa: E402  (bench/streets.py)

GOAL_SECONDS, GOAL_RATIO = 10.0, 2.0


def views_table(pos, scene, views_per_pano, rng) -> pa.Table:
    """views.parquet's columns the pair stage reads (VIEW_COLUMNS, and scene_id) for P panoramas x V views."""
    P, V = len(pos), views_per_pano
    n = P * V
    heading = rng.uniform(-180, 180, P)
    yaw = rng.uniform(-180, 180, n)
    cols = {"view_id": [f"p{i}-{k}" for i in range(P) for k in range(V)],
            "pano_id": np.repeat([f"p{i}" for i in range(P)], V).tolist(),
            "scene_id": np.repeat([f"s{s}" for s in scene], V).tolist(),
            "yaw_deg": yaw, "pitch_deg": rng.uniform(-45, 45, n), "roll_deg": np.zeros(n),
            "heading_deg": np.repeat(heading, V), "world_yaw_deg": (np.repeat(heading, V) + yaw + 180) % 360 - 180,
            "east_m": np.repeat(pos[:, 0], V), "north_m": np.repeat(pos[:, 1], V), "up_m": np.repeat(pos[:, 2], V),
            "shard": ["views/views-000000.tar"] * n, "offset": np.arange(n, dtype=np.int64) * 512,
            "size": np.full(n, 500, np.int64), "crc32": np.zeros(n, np.int64)}
    want = set(VIEW_COLUMNS) | {"scene_id"}
    return pa.table({f.name: pa.array(cols[f.name], f.type) for f in VIEW_SCHEMA if f.name in want})


def bench_select(n_panos: int, views_per_pano: int, repeats: int) -> bool:
    rng = np.random.default_rng(0)
    pos, scene = streets(n_panos, rng)
    views = views_table(pos, scene, views_per_pano, rng)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        t = pair_views(views, max_translation=10.0, seed=0).table
        best = min(best, time.perf_counter() - t0)
    same = pc.equal(t.column("pano1"), t.column("pano2")).to_numpy(zero_copy_only=False)
    print(f"(1) {n_panos} panoramas x {views_per_pano} views, --max-translation 10: {t.num_rows} pairs "
          f"({same.sum()} same-panorama, {(~same).sum()} cross, max translation "
          f"{pc.max(t.column('translation_m')).as_py():.2f} m)")
    print(f"    pairing with all labels (pair_views: neighbours, draws, labels, cuts, order) {best:.2f} s "
          f"(best of {repeats}, {t.num_rows / best / 1e6:.2f} M pairs/s); goal < {GOAL_SECONDS:.0f} s: "
          f"{'PASS' if best < GOAL_SECONDS else 'MISS'}")
    return best < GOAL_SECONDS


def make_view_dir(root: Path, n_panos: int, views_per_pano: int) -> Path:
    """A DIR with real JPEG crops (from the sample panoramas) in view shards, via the test fixture."""
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    import conftest  # noqa: F401  (first: it defines the sample folder pair_support reads)
    from pair_support import PANOS, make_views_dir
    imgs = sorted(PANOS.glob("*.jpg"))
    rows = [{"pano_id": f"p{i:04d}", "path": str(imgs[i % len(imgs)]), "heading_deg": 0.0}
            for i in range(n_panos)]
    return make_views_dir(root, rows, views_per_pano=views_per_pano, size=256, render=True, per_shard=200)


def plain_copy(units, out: Path) -> int:
    """The same JPEG bytes, read with seek/read and written to one file per shard (fsync'd)."""
    total = 0
    for data_dir, rel, t in units:
        handles = {}
        with open(out / (rel.replace("/", "_") + ".bin"), "wb") as f:
            ref = {j: [t.column(f"view{j}_{c}").to_pylist() for c in ("shard", "offset", "size")] for j in "12"}
            for k in range(t.num_rows):
                for j in "12":
                    s, off, size = ref[j][0][k], ref[j][1][k], ref[j][2][k]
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
        rows = pair_views(pq.read_table(d / "views.parquet"), pairs_per_pano=100, test_pairs=0, shard_size=500,
                          seed=0).table
        units = [(str(d), rel, rows.filter(pc.equal(rows.column("shard"), rel)))
                 for rel in sorted(set(rows.column("shard").to_pylist()))]
        img_bytes = sum(pc.sum(t.column("view1_size")).as_py() + pc.sum(t.column("view2_size")).as_py()
                        for _, _, t in units)
        t_ours = t_copy = np.inf
        for _ in range(repeats):
            out = tmp / "copy"
            out.mkdir()
            t0 = time.perf_counter()
            plain_copy(units, out)
            t_copy = min(t_copy, time.perf_counter() - t0)
            shutil.rmtree(out)
            t0 = time.perf_counter()
            for data_dir, rel, t in units:
                write_pair_shard(data_dir, rel, t)
            t_ours = min(t_ours, time.perf_counter() - t0)
            shutil.rmtree(d / "pairs")
        mb = img_bytes / 1e6
        ratio = t_ours / t_copy
        print(f"(2) {rows.num_rows} pairs, {len(units)} shards, {mb:.0f} MB of JPEG bytes "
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
