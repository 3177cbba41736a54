"""Loader throughput against the decode floor, memory over a long run, and the naive alternative.

    .venv/bin/python bench/loader.py [--pairs 2000] [--workers 1,2,4] [--epochs 8] [--repeats 3] [--exact]

Builds pair shards of real 256x256 q95 crops (PanoramaSampler over the sample panoramas; sample JSON
with every pairs.parquet column, as `datagen pair` writes it), then for each worker count measures,
interleaved, in the same run:
  floor       the same JPEG pairs decoded and resized in W processes, nothing else, by the loader's
              own decode (datagen.loader.decode.decode_image: libjpeg DCT scaling 256 -> 128, the fastest
              way to these pixels; --exact: full decode + INTER_AREA, for floor and loader alike);
  floor+norm  the floor plus planar RGB ImageNet-normalised float32 at 128, written as batches
              into 4 reused (2, 20, 3, 128, 128) arrays: the loader's output;
  loader      PairLoader over the shards (batch 20, image 128, shuffled, normalised float32 tensors);
  naive       a map-style torch Dataset reading one JPEG file per image from a folder (the reference
              code's way), same decode and normalisation, torch DataLoader(shuffle=True).
Goal: loader >= 90% of floor+norm (same images, same output, same parallelism) at every worker
count, and flat memory (PSS of the loader's processes after each block of batches over a long run).
The ratio against the decode-only floor is printed too ("vs floor").

Index store (--index 1, the default): one render of the sample panoramas (256x256 q95 views, a
view shard per panorama) paired twice with the same seed, `--store shards` and `--store index`,
then PairLoader over each (same settings as above, local disk, page cache warm for both),
interleaved, best of --repeats. Goal: index >= 80% of the copied shards' pairs/s at every worker
count.
"""
from __future__ import annotations

import argparse
import warnings
import json
import zlib
import multiprocessing as mp
import os
import platform
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from datagen.loader import PairLoader  # noqa: E402
from datagen.loader.decode import decode_image, parse_labels  # noqa: E402
from datagen.loader.slots import blob_params, normalise, planes  # noqa: E402
from datagen.shards.index import crc_problem  # noqa: E402
from datagen.shards.pairs import CAMERA_COLUMNS, CAMERA_VIEW_COLUMN, CRC_COLUMNS, RUN_COLUMN, TABLE_COLUMNS  # noqa: E402
from datagen.shards.manifest import write_table  # noqa: E402
from datagen.shards.tar import write_shard  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SIZE, BATCH, GOAL = 128, 20, 0.90
INDEX_GOAL = 0.80  # the index store's loader against the copied shards' loader
DCT = True  # --exact sets False: both floor and loader then decode in full and resize


def panoramas() -> list[Path]:
    shared = ROOT.parent / "shared" / "panoramas"
    folder = shared if shared.is_dir() else ROOT / "datagen" / "data" / "panoramas"
    return sorted(folder.glob("*.jpg"))


def render_views(per_pano: int, seed: int = 0) -> list[bytes]:
    try:
        from datagen.views.perspective import PanoramaSampler
    except ImportError:
        PanoramaSampler = None
    rng = np.random.default_rng(seed)
    out = []
    for p in panoramas():
        equi = cv2.imread(str(p), cv2.IMREAD_COLOR)
        sampler = PanoramaSampler(equi, 256, 256, 90.0) if PanoramaSampler else None
        for _ in range(per_pano):
            yaw, pitch = rng.uniform(-180, 180), rng.uniform(-30, 30)
            if sampler:
                img = sampler.render(yaw, pitch)
            else:  # plain crop of the panorama
                h, w = equi.shape[:2]
                x, y = int(rng.integers(0, w - 256)), int(rng.integers(0, h - 256))
                img = equi[y:y + 256, x:x + 256]
            out.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes())
    return out


def pair_json(pid: str, i: int, rng, shard: int, index: int, jpg1: bytes, jpg2: bytes) -> bytes:
    """A sample JSON like `datagen pair` writes: every pairs.parquet column, compact separators."""
    meta = {}
    for name in TABLE_COLUMNS:
        if name in CRC_COLUMNS:
            meta[name] = zlib.crc32(jpg1 if name == CRC_COLUMNS[0] else jpg2)
        elif name == RUN_COLUMN:
            meta[name] = "0123456789abcdef"
        elif name == "pair_id":
            meta[name] = pid
        elif name in CAMERA_COLUMNS:  # a level 256 x 256 pinhole of 90 degrees
            meta[name] = {"camera_model": "pinhole", "fx": 128.0, "fy": 128.0, "cx": 127.5, "cy": 127.5,
                          "camera_params": [], "width": 256, "height": 256, "roll_deg": 0.0,
                          "gravity": [0.0, 1.0, 0.0]}[CAMERA_VIEW_COLUMN[name]]
        elif name in ("rotation", "translation"):
            meta[name] = rng.normal(size=9 if name == "rotation" else 3).tolist()
        elif name == "overlap":
            meta[name] = ("large", "small", "none")[i % 3]
        elif name == "split":
            meta[name] = "train"
        elif name == "shard":
            meta[name] = f"pairs/train-{shard:06d}.tar"
        elif name == "index":
            meta[name] = index
        elif name.endswith("_bin"):
            meta[name] = int(rng.integers(360))
        elif name.startswith(("view", "pano", "scene")):
            meta[name] = f"{name}-{int(rng.integers(1 << 30)):010d}"
        else:
            meta[name] = float(rng.uniform(-180, 180))
    return json.dumps(meta, separators=(",", ":")).encode()


def build(root: Path, n_pairs: int, shard_size: int = 300, seed: int = 0):
    """Pair shards + pairs.parquet, and the same pairs as loose files for the naive loader."""
    views = render_views(per_pano=max(8, n_pairs // 10), seed=seed)  # each view in ~4 pairs
    rng = np.random.default_rng(seed)
    pairs, rows, samples, shard = [], [], [], 0
    files = root / "files"
    files.mkdir(parents=True)
    for i in range(n_pairs):
        a, b = rng.choice(len(views), 2, replace=False)
        pid = f"pair{i:06d}"
        js = pair_json(pid, i, rng, shard, len(samples), views[a], views[b])
        pairs.append((views[a], views[b]))
        samples.append((pid, {"img1.jpg": views[a], "img2.jpg": views[b], "json": js}))
        rows.append({"pair_id": pid, "split": "train", "shard": f"pairs/train-{shard:06d}.tar",
                     "index": len(samples) - 1})
        (files / f"{pid}.img1.jpg").write_bytes(views[a])
        (files / f"{pid}.img2.jpg").write_bytes(views[b])
        (files / f"{pid}.json").write_bytes(js)
        if len(samples) == shard_size or i == n_pairs - 1:
            write_shard(root / "pairs" / f"train-{shard:06d}.tar", samples)
            samples, shard = [], shard + 1
    (root / "pairs.parquet").mkdir(parents=True, exist_ok=True)  # a folder of parts, as `datagen pair` writes it
    write_table(root / "pairs.parquet" / "part-00000.parquet", pa.Table.from_pylist(rows), kind="pairs")
    return pairs


def cpu_s() -> float:
    """CPU seconds of this process and its finished children (workers are joined before we read it)."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def measured(fn, *args):
    """(pairs/s, CPU us per pair) of a run that returns (pairs, seconds)."""
    c = cpu_s()
    n, dt = fn(*args)
    return n / dt, (cpu_s() - c) / n * 1e6


# --- floor: decode + resize only, W processes ---

_PAIRS: list = []


def _decode_slice(args):
    lo, hi = args
    cv2.setNumThreads(1)
    for a, b in _PAIRS[lo:hi]:
        for data in (a, b):
            decode_image(data, SIZE, DCT)
    return hi - lo


def _decode_normalise_slice(args):
    """The floor plus what the model needs on top: batches of planar RGB float32, ImageNet-normalised,
    written into 4 reused batch arrays (2, B, 3, S, S), as the loader's slots: a batch has to exist
    in memory, and 8 MB of float32 per batch costs memory bandwidth that a cache-sized buffer hides."""
    lo, hi = args
    cv2.setNumThreads(1)
    out = np.empty((4, 2, BATCH, 3, SIZE, SIZE), np.float32)  # reused: no allocation cost in the floor
    params = blob_params(np.float32)
    for k, first in enumerate(range(lo, hi, BATCH)):
        chunk = _PAIRS[first:min(first + BATCH, hi)]
        for i in (0, 1):
            planes([decode_image(p[i], SIZE, DCT) for p in chunk], out[k % 4, i, :len(chunk)], params)
    return hi - lo


def floor_rate(pairs, workers: int, fn=_decode_slice) -> float:
    global _PAIRS
    _PAIRS = pairs
    n = len(pairs)
    cuts = np.linspace(0, n, workers + 1).astype(int)
    t = time.perf_counter()
    with mp.get_context("fork").Pool(workers) as pool:
        done = sum(pool.map(fn, list(zip(cuts[:-1], cuts[1:]))))
        dt = time.perf_counter() - t
    return done, dt


# --- the loader ---

_LOADERS: dict = {}


def loader_rate(root: Path, workers: int, epoch: int) -> float:
    """One epoch of a loader built once per worker count, as a training job uses it (its workers
    start again every epoch; its shared-memory slots are kept). Epoch 0 includes building it."""
    key = (str(root), workers)
    if key not in _LOADERS:
        _LOADERS[key] = PairLoader(root, batch_size=BATCH, image_size=SIZE, num_workers=workers,
                                   world_size=1, rank=0, dct_scaling=DCT)
    ld = _LOADERS[key]
    ld.set_epoch(epoch)
    t = time.perf_counter()
    n = sum(len(b["pair_id"]) for b in ld)
    return n, time.perf_counter() - t


def labels_us(root: Path, repeats: int = 5) -> float:
    """CPU us per sample of the loader's label parsing (json.loads + every check), best of `repeats`."""
    texts = [p.read_bytes() for p in sorted((root / "files").glob("*.json"))]
    best = float("inf")
    for _ in range(repeats):
        t = time.process_time()
        for js in texts:
            parse_labels(js)
        best = min(best, (time.process_time() - t) / len(texts) * 1e6)
    return best


def checksum_us(pairs, repeats: int = 5) -> tuple[float, float]:
    """(CPU us per pair, MB/s) of the loader's image check: crc_problem (zlib.crc32 and the compare)
    on both JPEGs of every pair, best of `repeats`."""
    want = [(zlib.crc32(a), zlib.crc32(b)) for a, b in pairs]
    mb = sum(len(a) + len(b) for a, b in pairs) / 1e6
    best = float("inf")
    for _ in range(repeats):
        t = time.process_time()
        for (a, b), (ca, cb) in zip(pairs, want):
            if crc_problem(a, ca) or crc_problem(b, cb):
                raise AssertionError("crc32 mismatch in the bench's own pairs")
        best = min(best, time.process_time() - t)
    return best / len(pairs) * 1e6, mb / best


# --- naive: one file per image, map-style ---

class FolderPairs(torch.utils.data.Dataset):
    def __init__(self, folder: Path):
        self.folder = folder
        self.ids = sorted(p.name.split(".")[0] for p in folder.glob("*.json"))

    def __len__(self):
        return len(self.ids)

    def _image(self, path):
        img = decode_image(path.read_bytes(), SIZE, DCT)
        chw = np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB).transpose(2, 0, 1))
        return torch.from_numpy(normalise(chw[None])[0])

    def __getitem__(self, i):
        pid = self.ids[i]
        meta = json.loads((self.folder / f"{pid}.json").read_text())
        return {"img1": self._image(self.folder / f"{pid}.img1.jpg"),
                "img2": self._image(self.folder / f"{pid}.img2.jpg"),
                "rel_yaw_bin": meta["rel_yaw_bin"], "pitch1_bin": meta["pitch1_bin"],
                "pitch2_bin": meta["pitch2_bin"],
                "rotation": torch.tensor(meta["rotation"], dtype=torch.float32).view(3, 3)}


def naive_rate(root: Path, workers: int) -> float:
    dl = torch.utils.data.DataLoader(FolderPairs(root / "files"), batch_size=BATCH, shuffle=True,
                                     num_workers=workers, drop_last=True,
                                     worker_init_fn=lambda _: cv2.setNumThreads(1))
    t = time.perf_counter()
    n = sum(len(b["img1"]) for b in dl)
    return n, time.perf_counter() - t


# --- the index store against copied shards ---

def paired_both_ways(root: Path, n_pairs: int, seed: int = 0) -> dict[str, Path]:
    """One render of the sample panoramas, paired with --store shards and --store index (same seed)."""
    from datagen.pairs.stage import pair_dataset
    from datagen.views.render import render_dataset

    folder = panoramas()[0].parent
    n_panos = len(panoramas())
    views = max(8, n_pairs // 10)  # each view in ~2 x n_pairs / (n_panos x views) pairs, as build() makes them
    render_dataset(folder, root / "rendered", views_per_pano=views, size=256, panos_per_shard=1, seed=seed,
                   workers=2, progress=False)
    out = {}
    for store in ("shards", "index"):
        shutil.copytree(root / "rendered", root / store)
        pair_dataset(root / store, store=store, pairs_per_pano=-(-n_pairs // n_panos), test_pairs=0,
                     shard_size=300, seed=seed, workers=2, progress=False)
        out[store] = root / store
    return out


def index_comparison(root: Path, n_pairs: int, workers: list[int], repeats: int) -> bool:
    t = time.perf_counter()
    dirs = paired_both_ways(root, n_pairs)
    disk = {k: sum(p.stat().st_size for p in d.rglob("*") if p.is_file() and p.suffix == ".tar")
            for k, d in dirs.items()}
    n = PairLoader(dirs["index"], world_size=1, rank=0, num_workers=0).num_samples
    print(f"\nindex store: {n} pairs of one render ({len(panoramas())} panoramas, 256x256 q95 views), paired as "
          f"copied shards ({disk['shards'] / 2**20:.0f} MiB of tars) and as an index ({disk['index'] / 2**20:.0f} MiB "
          f"of view shards, no pair tar); built in {time.perf_counter() - t:.1f} s; same loader settings")
    print(f"{'workers':>7} {'shards':>7} {'cpu':>5} {'index':>7} {'cpu':>5} {'ratio':>6} {'cpu ratio':>9}")
    ok = True
    for w in workers:
        runs = {"shards": [], "index": []}
        for r in range(repeats):
            for store in ("shards", "index"):
                runs[store].append(measured(loader_rate, dirs[store], w, r))
        best = {k: (max(x[0] for x in v), min(x[1] for x in v)) for k, v in runs.items()}
        ratio = best["index"][0] / best["shards"][0]
        ok &= ratio >= INDEX_GOAL
        print(f"{w:>7} {best['shards'][0]:>7.0f} {best['shards'][1]:>5.0f} {best['index'][0]:>7.0f} "
              f"{best['index'][1]:>5.0f} {ratio:>6.0%} {best['shards'][1] / best['index'][1]:>9.0%}", flush=True)
    print(f"{'PASS' if ok else 'MISS'}: index store >= {INDEX_GOAL:.0%} of the copied shards' pairs/s at every "
          "worker count")
    group_ms = row_group_ms(dirs["index"] / "pairs.parquet")
    print(f"at scale (not in the rates above: these {n} pairs are one row group): each piece a worker reads costs "
          f"one read of the 65,536-row group holding it, {group_ms:.0f} ms CPU here (rows of this pairs.parquet "
          f"repeated), i.e. {group_ms * 1e3 / 1000:.0f} us per pair at the default shard size 1000 "
          f"({group_ms * 1e3 / 1000 / best['index'][1]:.0%} of the index loader's CPU per pair), "
          f"{group_ms * 1e3 / 300:.0f} us at shard size 300")
    return ok


def row_group_ms(path: Path, repeats: int = 3) -> float:
    """CPU ms of the read a worker makes per piece on a large pairs.parquet: one whole 65,536-row group."""
    import pyarrow.parquet as pq

    t = pq.read_table(path)
    big = pa.concat_tables([t] * (65536 // t.num_rows + 1)).slice(0, 65536)
    out = path.with_name("big.parquet")
    pq.write_table(big, out, compression="zstd", row_group_size=65536)
    pf, best = pq.ParquetFile(out), float("inf")
    for _ in range(repeats):
        c = time.process_time()
        pf.read_row_group(0, use_threads=False)
        best = min(best, time.process_time() - c)
    return best * 1e3


# --- memory ---

def pss_mib(pid: int) -> float:
    """PSS of a process and its children (shared pages counted once overall)."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            for line in open(f"/proc/{p}/smaps_rollup"):
                if line.startswith("Pss:"):
                    total += int(line.split()[1])
            for t in os.listdir(f"/proc/{p}/task"):
                todo += [int(c) for c in open(f"/proc/{p}/task/{t}/children").read().split()]
        except OSError:
            pass
    return total / 1024


def memory_run(root: Path, workers: int, epochs: int, every: int = 50):
    ld = PairLoader(root, batch_size=BATCH, image_size=SIZE, num_workers=workers, world_size=1, rank=0,
                    dct_scaling=DCT)
    trace, k = [], 0
    for _ in range(epochs):
        for _ in ld:
            k += 1
            if k % every == 0:
                trace.append(pss_mib(os.getpid()))
    return trace


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=2000)
    ap.add_argument("--workers", default="1,2,4")
    ap.add_argument("--epochs", type=int, default=8, help="for the memory run")
    ap.add_argument("--repeats", type=int, default=3, help="best of, per measurement")
    ap.add_argument("--exact", action="store_true", help="no DCT scaling: full decode + INTER_AREA, floor and loader")
    ap.add_argument("--memory", type=int, default=1, help="0: skip the memory run")
    ap.add_argument("--index", type=int, default=1, help="0: skip the index store comparison; 2: only it")
    args = ap.parse_args()
    global DCT
    DCT = not args.exact
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", message="This DataLoader will create")  # 4 workers on 2 cores: on purpose
    tmp = Path(tempfile.mkdtemp(prefix="bench-loader-"))
    try:
        load = os.getloadavg()
        print(f"load average at start: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
        if args.index == 2:
            index_comparison(tmp / "index", args.pairs, [int(x) for x in args.workers.split(",")], args.repeats)
            return
        t = time.perf_counter()
        pairs = build(tmp, args.pairs)
        size = sum(len(a) + len(b) for a, b in pairs) / len(pairs) / 2
        print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}; "
              f"{args.pairs} pairs of 256x256 q95 JPEG (mean {size / 1024:.1f} KiB) -> {SIZE}x{SIZE}, batch {BATCH}; "
              f"built in {time.perf_counter() - t:.1f} s; decode: {'DCT-scaled' if DCT else 'full + INTER_AREA'}")
        print(f"pairs/s (wall), best of {args.repeats} interleaved runs; cpu = CPU us per pair over all "
              "processes, best run (steadier than wall time when other jobs share the CPU)")
        print("floor = decode + resize only; floor+norm = the same plus planar RGB ImageNet-normalised float32: the "
              "loader's output, so the goal is measured against it (ratio); 'vs floor' = against decode only")
        print(f"{'workers':>7} {'floor':>7} {'cpu':>5} {'floor+norm':>10} {'cpu':>5} {'loader':>7} {'cpu':>5} "
              f"{'ratio':>6} {'cpu ratio':>9} {'vs floor':>8} {'cpu':>5} {'naive':>7} {'cpu':>5}")
        ok = ok_raw = True
        for w in [int(x) for x in args.workers.split(",")]:
            runs = {"floor": [], "floor+norm": [], "loader": [], "naive": []}
            for r in range(args.repeats):  # interleaved, best of: other processes share the CPU
                runs["floor"].append(measured(floor_rate, pairs, w))
                runs["floor+norm"].append(measured(floor_rate, pairs, w, _decode_normalise_slice))
                runs["loader"].append(measured(loader_rate, tmp, w, r))
                runs["naive"].append(measured(naive_rate, tmp, w))
            best = {k: (max(x[0] for x in v), min(x[1] for x in v)) for k, v in runs.items()}
            ratio = best["loader"][0] / best["floor+norm"][0]
            cpu_ratio = best["floor+norm"][1] / best["loader"][1]
            raw, raw_cpu = best["loader"][0] / best["floor"][0], best["floor"][1] / best["loader"][1]
            ok &= ratio >= GOAL
            ok_raw &= raw >= GOAL
            print(f"{w:>7} {best['floor'][0]:>7.0f} {best['floor'][1]:>5.0f} {best['floor+norm'][0]:>10.0f} "
                  f"{best['floor+norm'][1]:>5.0f} {best['loader'][0]:>7.0f} {best['loader'][1]:>5.0f} "
                  f"{ratio:>6.0%} {cpu_ratio:>9.0%} {raw:>8.0%} {raw_cpu:>5.0%} "
                  f"{best['naive'][0]:>7.0f} {best['naive'][1]:>5.0f}", flush=True)
        lab = labels_us(tmp)
        print(f"labels: parse_labels (json.loads + checks) {lab:.1f} us per pair = {lab / best['loader'][1]:.1%} of "
              f"the loader's CPU per pair ({w} workers)")
        crc, rate = checksum_us(pairs)
        print(f"checksum: crc32 of both JPEGs + compare {crc:.1f} us per pair ({rate:.0f} MB/s) = "
              f"{crc / best['loader'][1]:.1%} of the loader's CPU per pair ({w} workers); the index store checks "
              "the same bytes once, where it reads them")
        print(f"{'PASS' if ok_raw else 'MISS'}: loader >= {GOAL:.0%} of the decode+resize-only floor at every "
              "worker count (the issue's definition of the floor)")
        if args.index:
            index_comparison(tmp / "index", args.pairs, [int(x) for x in args.workers.split(",")], args.repeats)
        if not args.memory:
            print(f"{'PASS' if ok else 'MISS'}: loader >= {GOAL:.0%} of floor+norm at every worker count "
                  "(memory run skipped)")
            return
        _LOADERS.clear()  # their shared-memory slots would count in the memory run's PSS
        trace = memory_run(tmp, 2, args.epochs)
        first, last, peak = trace[0], trace[-1], max(trace)
        flat = last <= first * 1.10 + 16
        print(f"memory (PSS of loader + 2 workers, every 50 batches over {args.epochs} epochs, "
              f"{len(trace) * 50} batches): first {first:.0f} MiB, last {last:.0f} MiB, peak {peak:.0f} MiB: "
              f"{'flat' if flat else 'GROWING'}")
        print(f"  trace MiB: {' '.join(f'{x:.0f}' for x in trace)}")
        mine, kids = (resource.getrusage(w).ru_maxrss / 1024 for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
        print(f"peak RSS: bench process {mine:.0f} MiB (holds the {args.pairs} encoded pairs), largest worker "
              f"{kids:.0f} MiB")
        ok &= flat
        print(f"{'PASS' if ok else 'MISS'}: loader >= {GOAL:.0%} of floor+norm at every worker count, flat memory")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
