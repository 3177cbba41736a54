"""Renderer benchmark: this renderer vs py360convert.e2p, one core, JPEG in -> JPEG out.

The same seeded 100 views of each panorama are cut by both; each is timed end to end (decode
the panorama once, then crop and JPEG-encode every view) and split by stage. The floor is
JPEG-encoding our crops alone: no renderer can beat it, so "within 1.5x of the floor" means
decode + sampling cost at most half the encode.

Beside the default camera, the same panoramas are cut with per-view cameras at the same output
size (256x256): "cameras" draws each view's fov (uniform 60-120 deg) and roll (uniform +-45 deg)
with pitch as the default's (+-30 deg), so only the per-view camera machinery differs; "geocalib"
is GeoCalib's OpenPano sampling at 256 px (vertical fov 20-105, roll and pitch +-45 deg: more views
near a pole). Both draw, decode and render exactly as `datagen render` does (datagen.views.draws,
a sampler with coarse_check), the draws counted in the decode stage. The goal: per crop, at most
1.2x the default camera's time.

    .venv/bin/python bench/render.py [--views 100] [--repeats 3] [--clock wall|cpu] [--lenses]
    .venv/bin/python bench/render.py --cli [--panos 24] [--views 100] [--repeats 3]

The three measurements are interleaved panorama by panorama and each stage time is the best
over the repeats (the least disturbed by other processes); on a busy machine `--clock cpu`
(this process's CPU time; everything runs on one thread) is steadier.

--cli times the command a user runs: `python -m datagen render --panoramas DIR --out OUT --workers 1
--views-per-pano N` as a subprocess (wall time, process start and the manifests included) on `--panos`
copies of the samples under distinct names, and in the same run py360convert decoding each panorama
once and cutting + encoding the very views the render drew (yaw/pitch read from its views.parquet).
Both are repeated, interleaved; the best of each gives the ratio, the per-repeat ratios its range.
An untimed warm-up run comes first, and the subprocess may cache bytecode (in a temporary folder)
as an installed package has it. `--cv2-threads 1` pins OpenCV's own thread pool in the render
(OPENCV_FOR_THREADS_NUM; by default it uses every core even with --workers 1).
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

from datagen.sources.panorama import needed_width, read_panorama  # noqa: E402
from datagen.views.draws import ViewSpec, draw_views  # noqa: E402
from datagen.views.inputs import check_params  # noqa: E402
from datagen.views.perspective import PanoramaSampler  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SIZE, FOV, QUALITY = 256, 90.0, 95
GOAL_VS_PY360, GOAL_VS_FLOOR, GOAL_CLI, GOAL_CAMERAS = 17.0, 1.5, 13.0, 1.2
CAMERA_SETS = {"cameras": dict(fov="uniform:60:120", roll="uniform:-45:45"),
               "geocalib": dict(fov="uniform:20:105", fov_axis="vertical", roll="uniform:-45:45",
                                pitch="uniform:-45:45")}
# lenses (no goal: a ray per pixel through Newton, and more per-pixel maps): a per-view radial k1, a fisheye
LENS_SETS = {"radial": dict(fov="uniform:60:100", roll="uniform:-45:45", lens="radial",
                            lens_params=["k1=uniform:-0.2:0.1"]),
             "kb-190": dict(fov=190.0, lens="kb", lens_params=["k1=0.02"])}
clock = time.perf_counter


def panorama_files() -> list[Path]:
    """The five sample panoramas the package ships (copies of the shared CC0 ones)."""
    for folder in (ROOT / "datagen" / "data" / "panoramas",):
        if folder.is_dir():
            return sorted(folder.glob("*.jpg"))
    raise SystemExit("no sample panoramas found")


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


def camera_spec(kw: dict, n: int) -> ViewSpec:
    p = check_params(views_per_pano=n, size=SIZE, fov=kw.get("fov", FOV), pitch_min=-30.0, pitch_max=30.0, seed=0,
                     quality=QUALITY, panos_per_shard=10, **{k: v for k, v in kw.items() if k != "fov"})
    return ViewSpec.from_params(p)


def run_cameras(blob, key, spec, n, t):
    """As `datagen render` cuts a panorama with per-view cameras: draw, decode once, render, encode."""
    t0 = clock()
    v = draw_views(spec, 0, key, n)
    need = max(needed_width(c.width, h) for c, h in set(zip(v.cameras, v.hfov)))
    equi = read_panorama(blob, name="bench", min_width=need)
    sampler = PanoramaSampler(equi, camera=v.cameras[0], coarse_check=not spec.is_default, hfov_deg=v.hfov[0])
    t1 = clock()
    t["decode"] += t1 - t0
    for k in range(n):
        t1 = clock()
        img = sampler.render(v.yaw[k], v.pitch[k], v.roll[k], camera=v.cameras[k], hfov_deg=v.hfov[k])
        t2 = clock()
        encode(img)
        t3 = clock()
        t["sampling"] += t2 - t1
        t["encode"] += t3 - t2
    t.setdefault("coarse", 0)
    t["coarse"] += sampler.coarse_views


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


def run_all(blobs, vs, specs=()):
    """One repeat; all are interleaved panorama by panorama so that they share whatever load other
    processes put on the machine meanwhile."""
    ours, py, floor = ({k: 0.0 for k in ("decode", "sampling", "encode")} for _ in range(3))
    cams = [{k: 0.0 for k in ("decode", "sampling", "encode")} for _ in specs]
    for i, blob in enumerate(blobs):
        crops = []
        run_ours(blob, vs, ours, crops)
        run_floor(crops, floor)
        for spec, t in zip(specs, cams):
            run_cameras(blob, f"p{i}", spec, len(vs), t)
        run_py360(blob, vs, py)
    return (ours, py, floor, *cams)


def best(runs):
    """Per-stage minimum over repeats (the least disturbed by other processes on the machine)."""
    return {k: min(r[k] for r in runs) for k in runs[0]}


def cli_render(panos: Path, out: Path, n_views: int, cv2_threads: int | None = None) -> float:
    """Wall seconds of `datagen render --workers 1` as a user runs it (a fresh process)."""
    import shutil
    import subprocess
    import sys

    shutil.rmtree(out, ignore_errors=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "PYTHONPYCACHEPREFIX": str(out.parent / "pycache")}
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    if cv2_threads:
        env["OPENCV_FOR_THREADS_NUM"] = str(cv2_threads)
    cmd = [sys.executable, "-m", "datagen", "render", "--panoramas", str(panos), "--out", str(out),
           "--workers", "1", "--views-per-pano", str(n_views)]
    import resource
    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    CPU.append(c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime)  # all its threads' CPU seconds
    return wall


CPU: list[float] = []  # CPU seconds of each timed run (the CLI's, then py360convert's), for a busy machine


def py360_pipeline(panos: Path, out: Path) -> tuple[float, int]:
    """Wall seconds of py360convert (decode once, e2p + encode q95 each view) on the render's views."""
    import py360convert
    import pyarrow.parquet as pq

    rows = pq.read_table(out / "views.parquet", columns=["pano_id", "yaw_deg", "pitch_deg"]).to_pylist()
    by_pano: dict[str, list] = {}
    for r in rows:
        by_pano.setdefault(r["pano_id"], []).append((r["yaw_deg"], r["pitch_deg"]))
    t0, c0 = time.perf_counter(), time.process_time()
    for f in sorted(panos.glob("*.jpg")):
        equi = cv2.imdecode(np.frombuffer(f.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
        for yaw, pitch in by_pano[f.stem]:
            encode(py360convert.e2p(equi, FOV, float(yaw), float(pitch), (SIZE, SIZE), mode="bilinear"))
    CPU.append(time.process_time() - c0)
    return time.perf_counter() - t0, len(rows)


def main_cli(args) -> int:
    import tempfile

    files = panorama_files()
    with tempfile.TemporaryDirectory(prefix="bench-render-") as tmp:
        panos, out = Path(tmp) / "panos", Path(tmp) / "out"
        panos.mkdir()
        for i in range(args.panos):  # distinct names, so distinct view streams
            src = files[i % len(files)]
            (panos / f"p{i:03d}_{src.stem}.jpg").write_bytes(src.read_bytes())
        n = args.panos * args.views
        print(f"render CLI benchmark: {args.panos} panoramas (copies of {', '.join(f.name for f in files)}), "
              f"{args.views} views each, {SIZE}x{SIZE} fov {FOV:g}, JPEG q{QUALITY}; `datagen render --workers 1` "
              f"(a subprocess, wall clock, cv2 threads {args.cv2_threads or 'default'}) vs py360convert in "
              f"this process (one thread), {args.repeats} interleaved repeats "
              f"({platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
              f"load average {os.getloadavg()[0]:.2f})")
        cli_render(panos, out, 1, args.cv2_threads)  # warm-up: file cache, bytecode
        CPU.clear()
        cli_s, py_s = [], []
        for _ in range(args.repeats):
            cli_s.append(cli_render(panos, out, args.views, args.cv2_threads))
            t, rows = py360_pipeline(panos, out)
            assert rows == n, (rows, n)
            py_s.append(t)
    ratios = [p / c for c, p in zip(cli_s, py_s)]
    print(f"  datagen render CLI {n / min(cli_s):8.1f} views/s   best {min(cli_s):.2f} s "
          f"(runs {', '.join(f'{t:.2f}' for t in cli_s)})")
    print(f"  py360convert       {n / min(py_s):8.1f} views/s   best {min(py_s):.2f} s "
          f"(runs {', '.join(f'{t:.2f}' for t in py_s)})")
    ratio = min(py_s) / min(cli_s)
    print(f"datagen render CLI / py360convert: {ratio:.1f}x (per repeat {min(ratios):.1f}-{max(ratios):.1f}x)  "
          f"(goal >= {GOAL_CLI:g}x)  {'PASS' if ratio >= GOAL_CLI else 'MISS'}")
    cli_cpu, py_cpu = CPU[0::2], CPU[1::2]
    print(f"  in CPU seconds (steadier on a busy machine): CLI best {min(cli_cpu):.2f} s, py360convert best "
          f"{min(py_cpu):.2f} s: {min(py_cpu) / min(cli_cpu):.1f}x")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=100, help="views per panorama")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats (the best is reported)")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    ap.add_argument("--lenses", action="store_true", help="also time two lens models (radial, kb fisheye)")
    ap.add_argument("--cli", action="store_true", help="time `datagen render --workers 1` through the CLI")
    ap.add_argument("--panos", type=int, default=24, help="with --cli: panoramas (copies of the samples)")
    ap.add_argument("--cv2-threads", type=int, default=None, help="with --cli: OpenCV threads in the render")
    args = ap.parse_args()
    if args.cli:
        return main_cli(args)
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

    sets = {**CAMERA_SETS, **(LENS_SETS if args.lenses else {})}
    specs = [camera_spec(kw, len(vs)) for kw in sets.values()]
    run_all(blobs[:1], vs[:5], [camera_spec(kw, 5) for kw in sets.values()])  # warm-up
    runs = [run_all(blobs, vs, specs) for _ in range(args.repeats)]
    ours_t, py, floor_t, *cams_t = (best([r[i] for r in runs]) for i in range(3 + len(specs)))
    floor_s = floor_t["encode"]

    def line(label, t):
        total = sum(v for k, v in t.items() if k != "coarse")
        ms = {k: 1e3 * v / n for k, v in t.items()}
        coarse = f", coarse maps {t['coarse'] / n:.0%}" if "coarse" in t else ""
        print(f"  {label:<14} {n / total:8.1f} crops/s   per crop: decode {ms['decode']:.3f} ms, "
              f"sampling {ms['sampling']:.3f} ms, encode {ms['encode']:.3f} ms{coarse}")
        return n / total

    print("end to end (decode once per panorama + crop + encode every view):")
    r_ours = line("datagen", ours_t)
    r_cams = [line(name, t) for name, t in zip(sets, cams_t)]
    r_py = line("py360convert", py)
    r_floor = n / floor_s
    print(f"  {'floor':<14} {r_floor:8.1f} crops/s   (JPEG encode of the crops alone, {1e3 * floor_s / n:.3f} ms)")
    speedup = r_ours / r_py
    vs_floor = r_floor / r_ours
    ok1, ok2 = speedup >= GOAL_VS_PY360, vs_floor <= GOAL_VS_FLOOR
    print(f"datagen / py360convert: {speedup:.1f}x  (goal >= {GOAL_VS_PY360:g}x)  {'PASS' if ok1 else 'MISS'}")
    print(f"floor / datagen:        {vs_floor:.2f}x  (goal <= {GOAL_VS_FLOOR:g}x)  {'PASS' if ok2 else 'MISS'}")
    for name, r in zip(sets, r_cams):
        ratio = r_ours / r
        goal = (f"(goal <= {GOAL_CAMERAS:g}x)  {'PASS' if ratio <= GOAL_CAMERAS else 'MISS'}" if name in CAMERA_SETS
                else "(no goal)")
        print(f"{name} / default, time per crop: {ratio:.2f}x  {goal};  {name} / py360convert: {r / r_py:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
