"""Pairing a real render through the CLI, both stores: what a user runs, what it costs.

A catalog of N panoramas on random-walk streets (bench/streets.py positions, the five sample
panoramas as their images) is rendered with `datagen render` (small views), then paired with
`datagen pair DIR --max-translation 10 --store shards` and `--store index` (same seed, so the
same pairs). Printed per store: pairs, wall seconds, the peak RSS of the largest process of the
run (driver or worker: getrusage of the children of a small launcher that does nothing else),
and the bytes written (pair shards vs the view shards they copy from). Over two catalog sizes it
prints the growth of that peak per added pair: the fixed part (imports, Arrow pools) does not
grow, and the goal is that nothing else grows either (bounded units).

    .venv/bin/python bench/pair_cli.py [--panos 1000 4000] [--views-per-pano 10] [--size 32] [--workers 2]
"""
from __future__ import annotations

import argparse
import csv
import json
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from streets import streets  # bench/streets.py

ROOT = Path(__file__).resolve().parents[1]
PANORAMAS = sorted((ROOT / "datagen" / "data" / "panoramas").glob("*.jpg")) or sorted(
    (ROOT.parent / "shared" / "panoramas").glob("*.jpg"))
# Runs the CLI and reports the largest RSS of it and its workers; imports nothing heavy itself.
LAUNCHER = ("import resource, subprocess, sys, json, time; t = time.perf_counter(); "
            "r = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
            "print(json.dumps({'rc': r.returncode, 'out': r.stdout, 'err': r.stderr[-2000:], "
            "'seconds': time.perf_counter() - t, "
            "'rss': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024}))")


def run(*args) -> dict:
    datagen = [sys.executable, "-c", "from datagen.cli import app; app()"]
    out = subprocess.run([sys.executable, "-c", LAUNCHER, *datagen, *map(str, args)], capture_output=True,
                         text=True, check=True)
    r = json.loads(out.stdout)
    if r["rc"]:
        sys.exit(f"datagen {' '.join(map(str, args))}: rc {r['rc']}\n{r['err']}")
    return r


def catalog(path: Path, n: int) -> None:
    pos, scene = streets(n, np.random.default_rng(0))
    heading = np.random.default_rng(1).uniform(0, 360, n)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["pano_id", "path", "scene_id", "x_m", "y_m", "z_m", "heading_deg"])
        for i in range(n):
            w.writerow([f"p{i:06d}", PANORAMAS[i % len(PANORAMAS)], f"street{scene[i]}", *pos[i].round(3),
                        round(heading[i], 3)])


def folder_bytes(d: Path) -> int:
    return sum(p.stat().st_size for p in d.glob("*.tar")) if d.is_dir() else 0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--panos", type=int, nargs="+", default=[1000, 4000])
    ap.add_argument("--views-per-pano", type=int, default=10)
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    print(f"host: {platform.node()}, python {platform.python_version()}; {args.views_per_pano} views of "
          f"{args.size} px per panorama, --max-translation 10, --workers {args.workers}")
    peaks: dict = {}
    for n in args.panos:
        tmp = Path(tempfile.mkdtemp(prefix="pair_cli_"))
        try:
            catalog(tmp / "catalog.csv", n)
            r = run("render", "--out", tmp / "shards", "--panoramas", tmp / "catalog.csv", "--views-per-pano",
                    args.views_per_pano, "--size", args.size, "--workers", args.workers, "--allow-small")
            print(f"{n} panoramas: render {r['seconds']:.1f} s, view shards "
                  f"{folder_bytes(tmp / 'shards' / 'views') / 1e6:.1f} MB")
            shutil.copytree(tmp / "shards", tmp / "index")
            for store in ("shards", "index"):
                d = tmp / store
                r = run("pair", d, "--max-translation", 10, "--workers", args.workers, "--store", store)
                pairs = int(r["out"].split(": ", 1)[1].split()[0])
                peaks.setdefault(store, []).append((pairs, r["rss"]))
                pb = folder_bytes(d / "pairs")
                print(f"  pair --store {store:6s}: {pairs} pairs in {r['seconds']:.1f} s; largest process "
                      f"{r['rss'] / 2**20:.0f} MiB; pair shards {pb / 1e6:.1f} MB "
                      f"({pb / max(1, folder_bytes(d / 'views')):.1f}x the view shards), "
                      f"pairs.parquet {folder_bytes(d / 'pairs.parquet') / 1e6:.1f} MB")
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    for store, pk in peaks.items():
        if len(pk) > 1 and pk[-1][0] > pk[0][0]:
            grow = (pk[-1][1] - pk[0][1]) / (pk[-1][0] - pk[0][0])
            print(f"  --store {store}: peak RSS grows {grow:.0f} B per added pair from {pk[0][0]} to {pk[-1][0]} "
                  f"pairs (goal <= 200 B; a bounded unit makes it ~0 once units are full)")


if __name__ == "__main__":
    main()
