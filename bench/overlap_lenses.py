"""The grid overlap's rate on lenses other than pinhole: pairs of radial and of kb cameras, every
view its own parameters and fov (per-view distributions: every camera distinct), 256 x 256, the
default GRID, both directions (`pair_overlaps`, what the pair stage calls), rotations of two views of
one panorama (yaw uniform, pitch +-30, roll +-20 degrees).

    .venv/bin/python bench/overlap_lenses.py [--pairs 10000] [--repeat 3]

Prints the best of `--repeat` timings in pairs/s per model (half the pairs each) and for the mix.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from datagen import geometry as geo
from datagen.cameras import KannalaBrandt, Radial
from datagen.cameras.overlap import Cameras, pair_overlaps


def cameras(kind: str, n: int, rng) -> Cameras:
    if kind == "radial":  # Brown k1, k2 and a fov the lens reaches before its fold
        cams = [Radial.from_fov(256, 256, f, params=(k1, k2)) for f, k1, k2 in
                zip(rng.uniform(60, 95, n), rng.uniform(-0.2, 0.05, n), rng.uniform(0.0, 0.03, n))]
    else:  # fisheyes up to 190 degrees (black corners past the image circle)
        cams = [KannalaBrandt.from_fov(256, 256, f, params=(k1, k2, 0.0, 0.0)) for f, k1, k2 in
                zip(rng.uniform(100, 190, n), rng.uniform(-0.04, 0.04, n), rng.uniform(-0.004, 0.004, n))]
    return Cameras.from_cameras(cams)


def rotations(n: int, rng) -> np.ndarray:
    r1 = geo.world_to_camera(rng.uniform(-180, 180, n), rng.uniform(-30, 30, n), rng.uniform(-20, 20, n))
    r2 = geo.world_to_camera(rng.uniform(-180, 180, n), rng.uniform(-30, 30, n), rng.uniform(-20, 20, n))
    return geo.relative_rotation(r1, r2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    half = args.pairs // 2
    total = 0.0
    for kind in ("radial", "kb"):
        c1, c2, r = cameras(kind, half, rng), cameras(kind, half, rng), rotations(half, rng)
        best = np.inf
        for _ in range(args.repeat):
            t = time.perf_counter()
            f12, f21 = pair_overlaps(c1, c2, r, method="grid")
            best = min(best, time.perf_counter() - t)
        total += best
        partial = float(np.mean((f12 > 0) & (f12 < 1)))
        print(f"{kind:7s} {half} pairs: {best:.3f} s, {half / best:,.0f} pairs/s (both directions; "
              f"{partial:.0%} partial, mean overlap12 {f12.mean():.3f})")
    print(f"mix     {2 * half} pairs: {total:.3f} s, {2 * half / total:,.0f} pairs/s")


if __name__ == "__main__":
    main()
