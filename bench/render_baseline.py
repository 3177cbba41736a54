"""The default camera's render against an earlier commit's, interleaved in one process.

    .venv/bin/python bench/render_baseline.py [--commit 22938f5] [--repeats 10]

The commit's `datagen/` is exported (`git archive`) into a temporary folder and imported under
another name (`datagen_then`: its imports rewritten), so both renderers run in this one process,
alternating panorama by panorama (the order flipped every repeat) and sharing whatever load the
machine has. Each cuts the same seeded 100 views (yaw uniform, pitch +-30 deg) of the five shared
panoramas, 256x256 at 90 deg, decode + sampler + render + JPEG q95, one thread, CPU time. Prints
each one's best and median time per crop and the per-repeat ratio (goal: this tree no slower).
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import importlib  # noqa: E402
import platform  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tarfile  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

cv2.setNumThreads(1)
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from render import panorama_files, views  # noqa: E402


def export_then(commit: str, dest: Path) -> None:
    """The commit's datagen/ as the package datagen_then under dest."""
    blob = subprocess.run(["git", "archive", commit, "datagen"], cwd=ROOT, capture_output=True, check=True).stdout
    with tempfile.TemporaryFile() as f:
        f.write(blob)
        f.seek(0)
        with tarfile.open(fileobj=f) as tar:
            tar.extractall(dest, filter="data")
    (dest / "datagen").rename(dest / "datagen_then")
    for py in (dest / "datagen_then").rglob("*.py"):
        text = py.read_text()
        py.write_text(re.sub(r"\bdatagen(?=[.\s])", "datagen_then", text))


def cut(perspective, panorama, blob, vs) -> float:
    t0 = time.process_time()
    sampler = perspective.PanoramaSampler(panorama.read_panorama(blob, name="bench"), 256, 256, 90.0)
    for yaw, pitch in vs:
        cv2.imencode(".jpg", sampler.render(yaw, pitch), [cv2.IMWRITE_JPEG_QUALITY, 95])
    return time.process_time() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--commit", default="22938f5", help="the earlier renderer (default: the last without cameras)")
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="render-baseline-") as tmp:
        export_then(args.commit, Path(tmp))
        sys.path.insert(0, tmp)
        sys.dont_write_bytecode = True
        then = (importlib.import_module("datagen_then.views.perspective"),
                importlib.import_module("datagen_then.sources.panorama"))
        now = (importlib.import_module("datagen.views.perspective"), importlib.import_module("datagen.sources.panorama"))
        blobs = [f.read_bytes() for f in panorama_files()]
        vs = views(100)
        print(f"default render, this tree vs {args.commit}: {len(blobs)} panoramas x {len(vs)} views, 256x256 fov 90, "
              f"q95, one thread, CPU time, {args.repeats} interleaved repeats ({platform.processor() or platform.machine()}, "
              f"{os.cpu_count()} cores, cv2 {cv2.__version__}, load average {os.getloadavg()[0]:.2f})")
        cut(*now, blobs[0], vs[:5]), cut(*then, blobs[0], vs[:5])  # warm-up
        t_now, t_then = [], []
        for rep in range(args.repeats):
            a = b = 0.0
            for blob in blobs:
                if rep % 2:
                    a += cut(*now, blob, vs)
                    b += cut(*then, blob, vs)
                else:
                    b += cut(*then, blob, vs)
                    a += cut(*now, blob, vs)
            t_now.append(a)
            t_then.append(b)
    n = len(blobs) * len(vs)
    for label, t in (("this tree", t_now), (args.commit, t_then)):
        ms = np.array(t) * 1e3 / n
        print(f"  {label:<10} best {ms.min():.3f} ms/crop, median {np.median(ms):.3f}")
    r = np.array(t_now) / np.array(t_then)
    print(f"this tree / {args.commit}: best {min(t_now) / min(t_then):.3f}x, per repeat median {np.median(r):.3f}x "
          f"(range {r.min():.3f}-{r.max():.3f})  (goal <= 1.0x within the spread)  load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
