"""The pair stage at scale, out of core: 10K, 100K and 1M panoramas x 10 views, no images.

views.parquet is written directly (VIEW_SCHEMA, stamped like the render's, streamed in chunks)
for panoramas on random-walk streets; `datagen pair --store index` pairs it (pairs.parquet with
each view's shard/offset/size, no tars). Each pairing runs in its own process; printed: pairs,
seconds, pairs/s, peak RSS of the driver (its VmHWM) and of the unit processes (getrusage of its
children: an upper bound, as Linux carries ru_maxrss over fork and exec), the VmHWM each draw and
shuffle unit reads at its end (the largest, and its bytes per pair above the RSS of a fresh
process after imports), and selection + labels CPU time per candidate pair.

    .venv/bin/python bench/pair_scale.py [--panos 10000 100000] [--views-per-pano 10] [--workers 2]
        [--pairs-per-pano N --cross-pairs-per-pano N] [--executor local|ray] [--keep DIR]
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from streets import streets  # noqa: E402  (bench/streets.py)

ROOT = Path(__file__).resolve().parents[1]
CHUNK_PANOS = 20_000
SHARD_VIEWS, VIEW_BYTES = 10_000, 20_480  # the stand-in view shards' layout


def write_views(data_dir: Path, n_panos: int, views_per_pano: int, seed: int = 0,
                row_group: int = 1 << 18) -> None:
    """DIR/views.parquet (VIEW_SCHEMA, version-stamped) + a finished render section, streamed."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from datagen import FORMAT_VERSION
    from datagen import geometry as geo
    from datagen.shards import manifest
    from datagen.shards.layout import VIEW_SCHEMA, VIEWS_KIND, VIEWS_PARQUET
    data_dir.mkdir(parents=True, exist_ok=True)
    pos, scene = streets(n_panos, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    schema = VIEW_SCHEMA.with_metadata({manifest.VERSION_KEY: str(FORMAT_VERSION).encode(),
                                        manifest.KIND_KEY: VIEWS_KIND.encode()})
    V = views_per_pano
    with pq.ParquetWriter(data_dir / VIEWS_PARQUET, schema, compression="zstd") as w:
        for p0 in range(0, n_panos, CHUNK_PANOS):
            P = min(CHUNK_PANOS, n_panos - p0)
            n = P * V
            ids = np.arange(p0, p0 + P)
            heading = rng.uniform(-180, 180, P)
            yaw, pitch = rng.uniform(-180, 180, n), rng.uniform(-45, 45, n)
            wy = (np.repeat(heading, V) + yaw + 180) % 360 - 180
            R = geo.world_to_camera(wy, pitch, np.zeros(n)).reshape(n, 9)
            pano = [f"p{i:07d}" for i in ids.tolist()]
            k = np.arange(n)
            cols = {"view_id": [f"{pano[i // V]}-{i % V:03d}" for i in range(n)],
                    "pano_id": np.repeat(pano, V), "scene_id": np.repeat([f"s{s}" for s in scene[ids].tolist()], V),
                    "yaw_deg": yaw, "pitch_deg": pitch, "roll_deg": np.zeros(n), "fov_deg": np.full(n, 90.0),
                    "width": np.full(n, 256, np.int32), "height": np.full(n, 256, np.int32),
                    "shard": [f"views/views-{(p0 * V + i) // SHARD_VIEWS:06d}.tar" for i in range(n)],
                    "offset": (p0 * V + k) % SHARD_VIEWS * VIEW_BYTES, "size": np.full(n, 19000, np.int64),
                    "heading_deg": np.repeat(heading, V), "pano_pitch_deg": np.zeros(n),
                    "pano_roll_deg": np.zeros(n), "world_yaw_deg": wy, "east_m": np.repeat(pos[ids, 0], V),
                    "north_m": np.repeat(pos[ids, 1], V), "up_m": np.repeat(pos[ids, 2], V),
                    "crc32": np.zeros(n, np.int64),  # stand-ins: the index store copies, never checks, it
                    "rotation": pa.ListArray.from_arrays(pa.array(np.arange(0, 9 * n + 1, 9, dtype=np.int32)),
                                                         pa.array(R.reshape(-1)))}
            # (columns the pair stage does not read, e.g. the camera block, are left null)
            w.write_table(pa.table({f.name: pa.nulls(n, f.type) if f.name not in cols
                                    else pa.array(cols[f.name], f.type) if not isinstance(cols[f.name], pa.Array)
                                    else cols[f.name] for f in VIEW_SCHEMA}, schema=schema), row_group_size=row_group)
    # stand-in view shards: sparse files of the size the offsets need (the index store checks sizes,
    # reads no byte); unhashed, so this folder is for pairing only (verify would reject it)
    records = []
    for i in range(-(-n_panos * V // SHARD_VIEWS)):
        rel = f"views/views-{i:06d}.tar"
        (data_dir / "views").mkdir(exist_ok=True)
        with open(data_dir / rel, "wb") as f:
            f.truncate(SHARD_VIEWS * VIEW_BYTES)
        records.append({"path": rel, "size": SHARD_VIEWS * VIEW_BYTES, "sha256": "stand-in: not hashed"})
    manifest.update_dataset(data_dir, "render", {"status": "complete", "shards": records})


def child(args) -> None:
    """Pair one DIR in this process; print a JSON line with the figures."""
    import resource
    from datagen.pairs.stage import pair_dataset
    t0 = time.perf_counter()
    kw = {} if args.pairs_per_pano is None else {"pairs_per_pano": args.pairs_per_pano}
    if args.cross_pairs_per_pano is not None:
        kw["cross_pairs_per_pano"] = args.cross_pairs_per_pano
    s = pair_dataset(args.child, max_translation=10.0, store="index", workers=args.workers, progress=False,
                     executor=args.executor, **kw)
    dt = time.perf_counter() - t0
    # VmHWM: Linux carries ru_maxrss over exec from the parent, so RUSAGE_SELF could report the bench's
    # own peak; the workers' RUSAGE_CHILDREN figure is an upper bound for the same reason.
    me = next(int(ln.split()[1]) for ln in open("/proc/self/status") if ln.startswith("VmHWM:")) * 1024
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
    print(json.dumps({"pairs": s.pairs, "seconds": dt, "driver_rss": me, "unit_rss": kids,
                      "peaks": s.peaks, "pid": os.getpid(), "candidates": s.candidates, "select_s": s.unit_seconds["select"],
                      "labels_s": s.unit_seconds["labels"], "waves": s.waves,
                      "same": sum(v for sp in s.counts.values() for v in sp["same"].values()),
                      "cross": sum(v for sp in s.counts.values() for v in sp["cross"].values())}))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--panos", type=int, nargs="+", default=[10_000, 100_000])
    ap.add_argument("--views-per-pano", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--pairs-per-pano", type=int)
    ap.add_argument("--cross-pairs-per-pano", type=int)
    ap.add_argument("--executor", default="local")
    ap.add_argument("--keep", type=Path, help="Write the DIRs here (kept) instead of a temporary folder.")
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)
    print(f"host: {platform.node()}, {os.cpu_count()} CPUs ({len(os.sched_getaffinity(0))} usable), "
          f"python {platform.python_version()}; --max-translation 10 --store index, {args.workers} workers, "
          f"executor {args.executor}, pairs-per-pano {args.pairs_per_pano or 'default'}, "
          f"cross-pairs-per-pano {args.cross_pairs_per_pano or 'default'}")
    root = args.keep or Path(tempfile.mkdtemp(prefix="pair_scale_"))
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    base = import_baseline(env)
    print(f"baseline: a fresh process after importing the units holds {base / 2**20:.0f} MiB (VmRSS)")
    rows = []
    try:
        for n in args.panos:
            d = root / f"p{n}"
            if not (d / "views.parquet").exists():
                t0 = time.perf_counter()
                write_views(d, n, args.views_per_pano)
                print(f"  {n} panoramas: views.parquet {(d / 'views.parquet').stat().st_size / 1e6:.0f} MB "
                      f"written in {time.perf_counter() - t0:.1f} s")
            cmd = [sys.executable, __file__, "--child", str(d), "--workers", str(args.workers),
                   "--executor", args.executor]
            for opt in ("pairs_per_pano", "cross_pairs_per_pano"):
                if getattr(args, opt) is not None:
                    cmd += [f"--{opt.replace('_', '-')}", str(getattr(args, opt))]
            out = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if out.returncode:
                print(out.stdout, out.stderr)
                raise SystemExit(f"pairing {n} panoramas failed")
            r = json.loads(out.stdout.strip().splitlines()[-1])
            r["panos"] = n
            rows.append(r)
            peak = max(r["driver_rss"], r["unit_rss"])
            print(f"  {n:>8} panoramas: {r['pairs']:>10} pairs ({r['same']} same, {r['cross']} cross) in "
                  f"{r['seconds']:.1f} s = {r['pairs'] / r['seconds'] / 1e6:.2f} M pairs/s "
                  f"({r['pairs'] / r['seconds'] / 1e6 / args.workers:.2f} per worker); peak RSS driver "
                  f"{r['driver_rss'] / 2**20:.0f} MiB, largest unit process {r['unit_rss'] / 2**20:.0f} MiB; "
                  f"{peak / max(1, r['pairs']):.0f} B of peak RSS per pair")
            for wave, (hwm, n_pairs, pid) in r["peaks"].items():
                where = " (ran in the driver: the driver's peak)" if pid == r["pid"] else ""
                print(f"            {wave} unit with the highest peak: VmHWM {hwm / 2**20:.0f} MiB{where}, {n_pairs} pairs "
                      f"in it: {(hwm - base) / max(1, n_pairs):.0f} B per pair above the baseline (goal <= 200)")
            sl = r["select_s"] + r["labels_s"]
            print(f"            selection + labels inside the units: {r['candidates']} candidates in {sl:.1f} "
                  f"CPU-s (select {r['select_s']:.1f}, labels {r['labels_s']:.1f}) = "
                  f"{r['candidates'] / sl / 1e6:.2f} M pairs/s per core (goal >= 0.5)")
            print("            waves (units, wall s): " + ", ".join(f"{k} {u} {t:.1f}" for k, (u, t) in r["waves"].items()))
            shutil.rmtree(d / "pairs.work", ignore_errors=True)
            shutil.rmtree(d / "pairs.parquet", ignore_errors=True)  # the folder of parts
            (d / "dataset.json").unlink(missing_ok=True)
            write_render_section(d)
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    if len(rows) > 1:
        a, b = rows[0], rows[-1]
        print(f"driver peak RSS at {b['panos']} / at {a['panos']}: {b['driver_rss'] / a['driver_rss']:.2f} "
              f"(goal <= 1.5); every process under 1 GiB: "
              f"{'PASS' if all(max(r['driver_rss'], r['unit_rss']) < 2**30 for r in rows) else 'MISS'}")


def import_baseline(env) -> int:
    """VmRSS of a fresh process that imported what a unit needs: the floor under every unit's peak."""
    code = ("import datagen.pairs.units, datagen.runtime.executor; print(next(int(l.split()[1]) for l in "
            "open('/proc/self/status') if l.startswith('VmRSS:')))")
    return int(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                              check=True).stdout) * 1024


def write_render_section(d: Path) -> None:
    from datagen.shards import manifest
    manifest.update_dataset(d, "render", {"status": "complete", "shards": []})


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
