"""Renderer benchmark: this renderer vs py360convert.e2p, one core, JPEG in -> JPEG out.

The same seeded 100 views of each panorama are cut by both; each is timed end to end (decode
the panorama once, then crop and JPEG-encode every view) and split by stage. The floor is
JPEG-encoding our crops alone: no renderer can beat it, so "within 1.5x of the floor" means
decode + sampling cost at most half the encode.

    .venv/bin/python bench/render.py [--views 100] [--repeats 3] [--clock wall|cpu]

The three measurements are interleaved panorama by panorama and each stage time is the best
over the repeats (the least disturbed by other processes); on a busy machine `--clock cpu`
(this process's CPU time; everything runs on one thread) is steadier.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

cv2.setNumThreads(1)

from datagen.sources.panorama import read_panorama  # noqa: E402
from datagen.views.perspective import PanoramaSampler  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SIZE, FOV, QUALITY = 256, 90.0, 95
GOAL_VS_PY360, GOAL_VS_FLOOR = 15.0, 1.5
clock = time.perf_counter


def panorama_files() -> list[Path]:
    shared = ROOT.parent / "shared" / "panoramas"
    folder = shared if shared.is_dir() else ROOT / "datagen" / "data" / "panoramas"
    return sorted(folder.glob("*.jpg"))


def views(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(-180.0, 180.0, n), rng.uniform(-30.0, 30.0, n)], axis=1)


def encode(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, QUALITY])
    assert ok
    return buf.tobytes()


def run_ours(blob, vs, t, crops):
    t0 = clock()
    equi = read_panorama(blob, name="bench")
    sampler = PanoramaSampler(equi, SIZE, SIZE, FOV)  # per-panorama setup counts as decode
    t1 = clock()
    t["decode"] += t1 - t0
    for yaw, pitch in vs:
        t1 = clock()
        img = sampler.render(yaw, pitch)
        t2 = clock()
        encode(img)
        t3 = clock()
        t["sampling"] += t2 - t1
        t["encode"] += t3 - t2
        crops.append(img)


def run_py360(blob, vs, t):
    import py360convert

    t0 = clock()
    equi = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR)
    t1 = clock()
    t["decode"] += t1 - t0
    for yaw, pitch in vs:
        t1 = clock()
        img = py360convert.e2p(equi, FOV, float(yaw), float(pitch), (SIZE, SIZE), mode="bilinear")
        t2 = clock()
        encode(img)
        t3 = clock()
        t["sampling"] += t2 - t1
        t["encode"] += t3 - t2


def run_floor(crops, t):
    t0 = clock()
    for img in crops:
        encode(img)
    t["encode"] += clock() - t0


def run_all(blobs, vs):
    """One repeat; the three are interleaved panorama by panorama so that they share whatever
    load other processes put on the machine meanwhile."""
    ours, py, floor = ({k: 0.0 for k in ("decode", "sampling", "encode")} for _ in range(3))
    for blob in blobs:
        crops = []
        run_ours(blob, vs, ours, crops)
        run_floor(crops, floor)
        run_py360(blob, vs, py)
    return ours, py, floor


def best(runs):
    """Per-stage minimum over repeats (the least disturbed by other processes on the machine)."""
    return {k: min(r[k] for r in runs) for k in runs[0]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=100, help="views per panorama")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats (the best is reported)")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    args = ap.parse_args()
    global clock
    clock = time.perf_counter if args.clock == "wall" else time.process_time

    files = panorama_files()
    blobs = [f.read_bytes() for f in files]
    vs = views(args.views)
    n = len(blobs) * len(vs)
    print(f"renderer benchmark: {len(files)} panoramas ({', '.join(f.name for f in files)}), "
          f"{len(vs)} views each, {SIZE}x{SIZE} fov {FOV:g}, JPEG q{QUALITY}, one thread "
          f"(cv2 {cv2.__version__}, {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"{args.clock} clock, load average {os.getloadavg()[0]:.2f})")

    run_all(blobs[:1], vs[:5])  # warm-up
    runs = [run_all(blobs, vs) for _ in range(args.repeats)]
    ours_t, py, floor_t = (best([r[i] for r in runs]) for i in range(3))
    floor_s = floor_t["encode"]

    def line(label, t):
        total = sum(t.values())
        ms = {k: 1e3 * v / n for k, v in t.items()}
        print(f"  {label:<14} {n / total:8.1f} crops/s   per crop: decode {ms['decode']:.3f} ms, "
              f"sampling {ms['sampling']:.3f} ms, encode {ms['encode']:.3f} ms")
        return n / total

    print("end to end (decode once per panorama + crop + encode every view):")
    r_ours = line("datagen", ours_t)
    r_py = line("py360convert", py)
    r_floor = n / floor_s
    print(f"  {'floor':<14} {r_floor:8.1f} crops/s   (JPEG encode of the crops alone, {1e3 * floor_s / n:.3f} ms)")
    speedup = r_ours / r_py
    vs_floor = r_floor / r_ours
    ok1, ok2 = speedup >= GOAL_VS_PY360, vs_floor <= GOAL_VS_FLOOR
    print(f"datagen / py360convert: {speedup:.1f}x  (goal >= {GOAL_VS_PY360:g}x)  {'PASS' if ok1 else 'MISS'}")
    print(f"floor / datagen:        {vs_floor:.2f}x  (goal <= {GOAL_VS_FLOOR:g}x)  {'PASS' if ok2 else 'MISS'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
