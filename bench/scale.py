"""Scale-out benchmark: render throughput on 1 and 2 local workers and on Ray (2 CPUs), the
per-unit overhead of each executor, and what a cluster would give by a simple stated model.

    .venv/bin/python bench/scale.py [--panos 10] [--views-per-pano 20] [--size 256] [--repeats 2]
                                    [--cores-per-machine 16] [--unit-crops 1000]

Same input for every configuration: --panos panoramas (the sample panoramas copied under new
names, one panorama per unit), --views-per-pano crops each. crops/s counts the whole
render_dataset call (pool start, rendering, merge); Ray's start is timed separately (paid once
per job). Overhead per unit: a no-op unit through each executor (200 of them, after a warm-up).
"""
from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from datagen.runtime.executor import map_units, ray_init  # noqa: E402
from datagen.views.render import render_dataset  # noqa: E402

SHARED = ROOT.parent / "shared" / "panoramas"
PANOS = SHARED if SHARED.is_dir() else ROOT / "datagen" / "data" / "panoramas"


def noop(x):
    return x


def _input(n: int, folder: Path) -> Path:
    src = sorted(PANOS.glob("*.jpg"))
    folder.mkdir(parents=True)
    for i in range(n):
        shutil.copy(src[i % len(src)], folder / f"p{i:03d}_{src[i % len(src)].name}")
    return folder


def _render(panos, out, args, **kw) -> float:
    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    s = render_dataset(panos, out, views_per_pano=args.views_per_pano, size=args.size, panos_per_shard=1,
                       progress=False, **kw)
    dt = time.perf_counter() - t
    assert s.views == args.panos * args.views_per_pano
    return dt


def _overhead(n: int, **kw) -> float:
    list(map_units(noop, list(range(20)), 2, **kw))  # warm-up (pool / Ray workers started)
    t = time.perf_counter()
    list(map_units(noop, list(range(n)), 2, **kw))
    return (time.perf_counter() - t) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--panos", type=int, default=8)
    ap.add_argument("--views-per-pano", type=int, default=100)
    ap.add_argument("--unit-crops", type=int, default=1000,
                    help="crops per unit in the cluster model (render's default: 10 panoramas x 100 views)")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--cores-per-machine", type=int, default=16)
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="dg-scale-"))
    try:
        panos = _input(args.panos, tmp / "panos")
        crops = args.panos * args.views_per_pano
        print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs visible, "
              f"python {platform.python_version()}")
        print(f"input: {args.panos} panoramas x {args.views_per_pano} views, {args.size}x{args.size}, "
              f"1 panorama per unit ({crops} crops per run); best of {args.repeats}")
        t0 = time.perf_counter()
        ray_init(None, 2)
        t_ray_start = time.perf_counter() - t0

        import cv2
        cv2.setNumThreads(1)  # one worker = one core (render pins pool workers to 1 thread too)
        best, first = {}, {}
        for name, kw in (("local, 1 worker", {"workers": 1}), ("local, 2 workers", {"workers": 2}),
                         ("ray, 2 CPUs", {"workers": 2, "executor": "ray"})):
            times = [_render(panos, tmp / "out", args, **kw) for _ in range(args.repeats)]
            first[name], best[name] = times[0], min(times)
        base = crops / best["local, 1 worker"]
        print(f"\n{'configuration':<18} {'first s':>8} {'best s':>8} {'crops/s':>9} {'vs 1 worker':>12}")
        for name, dt in best.items():
            print(f"{name:<18} {first[name]:8.2f} {dt:8.2f} {crops / dt:9.1f} {crops / dt / base:11.2f}x")
        t = time.perf_counter()
        list(map_units(noop, [0, 1], 2))
        print(f"(a local pool is started per call: {time.perf_counter() - t:.2f} s of each local 2-worker run; "
              f"Ray's workers stay up between calls, so its first run pays their start)")

        o_ray = _overhead(200, executor="ray")
        o_pool = _overhead(200)
        print(f"\nRay start (once per job): {t_ray_start:.2f} s")
        print(f"overhead per unit (no-op unit, 2 slots): ray {o_ray * 1e3:.2f} ms, "
              f"local pool {o_pool * 1e3:.2f} ms")

        # Model: each core renders at the measured one-worker rate r and pays the Ray overhead o
        # per unit of u crops; N machines of c cores then give N*c*u/(u/r + o) crops/s, until the
        # single driver's own per-unit cost (at most o, measured above with 2 slots) caps the unit
        # rate at 1/o units/s. Storage bandwidth is the other limit: bytes/crop x rate.
        r, u = base, args.unit_crops
        per_unit = u / r + o_ray
        size_b = sum(f.stat().st_size for f in (tmp / "out" / "views").glob("*.tar")) / crops
        cap = u / o_ray
        c = args.cores_per_machine
        print(f"\ncluster model: per-core rate r = {r:.1f} crops/s, unit = {u} crops, o = {o_ray * 1e3:.2f} ms/unit;"
              f"\n  N machines x {c} cores -> min(N*{c}*u/(u/r + o), u/o) crops/s; {size_b / 1e3:.1f} kB per crop")
        for n in (1, 10, 100, 1000):
            rate = min(n * c * u / per_unit, cap)
            print(f"  N={n:<5} {rate:12.0f} crops/s  {rate * size_b / 1e6:9.1f} MB/s to storage"
                  f"  1M panoramas x 100 views in {1e8 / rate / 3600:8.2f} h"
                  + ("  (driver-bound)" if rate >= cap else ""))
        print("  (the one-worker rate on this contended 2-core machine; a real core is likely faster)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
