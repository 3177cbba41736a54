"""`datagen pair`: choose pairs, label them, write pair shards copied from the view shards by offset.

Outputs under DIR: `pairs/{train,test}-NNNNNN.tar` (samples `<pair_id>.img1.jpg`, `.img2.jpg`,
`.json`), `pairs.parquet` (labels + shard + index), and a `pair` section in dataset.json
(parameters, counts, notes, per-shard sha256/size/count). Image bytes are never decoded.
"""
from __future__ import annotations

import inspect
import json
import os
import time
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from datagen import DatagenError
from datagen import executor as ex
from datagen import geometry as geo
from datagen.shards import manifest
from datagen.shards.layout import PAIRS_DIR, PAIRS_KIND, PAIRS_PARQUET, SPLITS, VIEWS_PARQUET
from datagen.shards.manifest import read_views
from datagen.pairs.select import LABEL_COLUMNS, pair_labels, parse_overlap_mix, parse_test_scenes, select_pairs, stream
from datagen.shards.tar import sha256_file, shard_name, write_shard
from datagen import storage
from datagen.progress import Bar
from datagen.storage import atomic_write, listdir, remove, remove_temporaries



@dataclass
class PairSummary:
    data_dir: str
    counts: dict = field(default_factory=dict)   # split -> "same"/"cross" -> overlap class -> n
    pairs: int = 0
    shards_written: int = 0
    shards_skipped: int = 0
    test_scenes: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    seconds: float = 0.0

    def total(self, split: str) -> int:
        return sum(sum(d.values()) for d in self.counts.get(split, {}).values())

    def __str__(self) -> str:
        lines = [f"paired {self.data_dir}: {self.pairs} pairs in {self.shards_written + self.shards_skipped} "
                 f"shards ({self.shards_written} written, {self.shards_skipped} already complete) "
                 f"in {self.seconds:.1f} s"]
        for split, kinds in self.counts.items():
            parts = [f"{kind} " + "/".join(str(n) for n in ov.values()) for kind, ov in kinds.items()]
            lines.append(f"  {split}: {self.total(split)} ({', '.join(parts)}; large/small/none)")
        if self.test_scenes:
            shown = ", ".join(self.test_scenes[:5]) + (" ..." if len(self.test_scenes) > 5 else "")
            lines.append(f"  test scenes ({len(self.test_scenes)}): {shown}")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


# --- inputs ---

def check_positions(views: dict[str, np.ndarray], where: str) -> None:
    """Cross-panorama pairing needs a finite position for every panorama."""
    pos = np.stack([np.asarray(views[c], float) for c in ("east_m", "north_m", "up_m")], axis=1)
    bad = ~np.isfinite(pos).all(axis=1)
    if bad.all():
        raise DatagenError(f"{where}: no panorama has a position (east_m/north_m/up_m are NaN); "
                           "--max-translation needs positions in the catalog")
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DatagenError(f"{where}: panorama {str(views['pano_id'][i])!r} has no position (NaN), "
                           f"{len(np.unique(views['pano_id'][bad]))} panorama(s) in all; "
                           "--max-translation needs a position for every panorama")


def write_pair_shard(unit: tuple) -> dict:
    """One work unit: (data_dir, shard relpath, shard_columns(...)); JSON built here, in the worker."""
    data_dir, rel, cols = unit
    wanted: dict[str, list[tuple[int, int]]] = {}
    for j in ("1", "2"):
        for src, off, size in zip(cols[f"_src{j}"].tolist(), cols[f"_off{j}"].tolist(), cols[f"_size{j}"].tolist()):
            wanted.setdefault(src, []).append((off, size))
    got = {src: storage.read_ranges(storage.join(data_dir, src), r) for src, r in sorted(wanted.items())}
    src = {j: (cols[f"_src{j}"].tolist(), cols[f"_off{j}"].tolist(), cols[f"_size{j}"].tolist()) for j in "12"}
    out = []
    for k, (pair_id, js) in enumerate(zip(cols["pair_id"].tolist(), sample_jsons(cols))):
        img = [got[src[j][0][k]][(src[j][1][k], src[j][2][k])] for j in "12"]
        out.append((pair_id, {"img1.jpg": img[0], "img2.jpg": img[1], "json": js}))
    info = write_shard(storage.join(data_dir, rel), out)
    return {"path": rel, "count": info.count, "size": info.size, "sha256": info.sha256}


def _map(fn, units, workers, executor, ray_address, on_done):
    if executor in (None, "local"):
        return ex.map_units(fn, units, workers, on_done=on_done)
    params = inspect.signature(ex.map_units).parameters
    if "executor" not in params:
        raise DatagenError(f"executor {executor!r} is not available (use local)")
    kw = {"executor": executor}
    if "ray_address" in params:
        kw["ray_address"] = ray_address
    return ex.map_units(fn, units, workers, on_done=on_done, **kw)


# --- the table ---

def pairs_table(rows: dict[str, np.ndarray]) -> pa.Table:
    cols = {}
    for name in (*LABEL_COLUMNS, "shard", "index"):
        v = rows[name]
        if name in ("rotation", "translation"):
            flat = np.ascontiguousarray(v, dtype=np.float64)
            offsets = np.arange(0, flat.size + 1, flat.shape[1], dtype=np.int32)
            cols[name] = pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat.reshape(-1)))
        elif v.dtype.kind in "US" or v.dtype == object:
            cols[name] = pa.array(v.astype(str), type=pa.string())
        elif v.dtype.kind in "iu":
            cols[name] = pa.array(v.astype(np.int64))
        else:
            cols[name] = pa.array(v.astype(np.float64))
    return pa.table(cols)


def sample_jsons(cols: dict[str, np.ndarray]) -> list[bytes]:
    """Each pair's JSON (the pairs.parquet columns, same order); numpy -> Python once per column."""
    names = (*LABEL_COLUMNS, "shard", "index")
    lists = [cols[name].tolist() for name in names]  # floats, ints, str; rotation/translation as lists
    dumps = json.JSONEncoder(ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode
    return [dumps(dict(zip(names, values))).encode("utf-8") for values in zip(*lists)]


def shard_columns(rows: dict[str, np.ndarray], views: dict[str, np.ndarray], ks) -> dict[str, np.ndarray]:
    """One shard's work: its label columns plus where each view's JPEG lies (numpy, cheap to pickle)."""
    ks = np.arange(ks.start, ks.stop) if isinstance(ks, range) else np.asarray(ks)
    cols = {name: rows[name][ks] for name in (*LABEL_COLUMNS, "shard", "index")}
    for j in ("1", "2"):
        r = rows[f"_row{j}"][ks]
        cols[f"_src{j}"] = views["shard"][r]
        cols[f"_off{j}"] = np.asarray(views["offset"], np.int64)[r]
        cols[f"_size{j}"] = np.asarray(views["size"], np.int64)[r]
    return cols


def build_pairs(views, sel, *, shard_size: int, seed: int) -> dict[str, np.ndarray]:
    """Label rows in final order: train then test, each globally shuffled, with pair_id/shard/index."""
    parts = []
    for code, split in enumerate(SPLITS):
        idx = np.flatnonzero(sel.split == code)
        idx = idx[stream(seed, f"shuffle-{split}").permutation(len(idx))]
        parts.append((split, idx))
    order = np.concatenate([p[1] for p in parts]).astype(np.int64)
    rows = pair_labels(views, sel.view1[order], sel.view2[order])
    split_col, pid, shard, index = [], [], [], []
    for split, idx in parts:
        k = np.arange(len(idx))
        split_col.append(np.full(len(idx), split))
        pid.append(np.char.add(f"{split}-", np.char.zfill(k.astype(str), 8)) if len(k) else np.zeros(0, str))
        names = np.array([f"{PAIRS_DIR}/{shard_name(split, i)}" for i in range(-(-len(idx) // shard_size))])
        shard.append(names[k // shard_size])
        index.append(k % shard_size)
    rows["split"] = np.concatenate(split_col).astype(str)
    rows["pair_id"] = np.concatenate(pid).astype(str)
    rows["shard"] = np.concatenate(shard).astype(str)
    rows["index"] = np.concatenate(index).astype(np.int64)
    rows["_row1"], rows["_row2"] = sel.view1[order], sel.view2[order]
    return rows


def _counts(rows) -> dict:
    out: dict = {}
    same = rows["pano1"] == rows["pano2"]
    for split in SPLITS:
        m = rows["split"] == split
        out[split] = {kind: {c: int(np.sum(m & (same == (kind == "same")) & (rows["overlap"] == c)))
                             for c in geo.OVERLAP_CLASSES} for kind in ("same", "cross")}
    return out


def pair_dataset(data_dir, *, max_translation=None, min_translation=None, pairs_per_pano=None,
                 cross_pairs_per_pano=None, overlap_mix="natural", test_pairs=1000, test_scenes=None,
                 shard_size=1000, seed=0, workers=None, overwrite=False, executor="local", ray_address=None,
                 progress=True) -> PairSummary:
    """Pair the views of DIR (written by `datagen render`) into pair shards and pairs.parquet."""
    t0 = time.perf_counter()
    data_dir = storage.path(storage.check_output_path(data_dir, "DIR"))  # a Path, or a UrlPath for s3://...
    views_path = data_dir / VIEWS_PARQUET
    if int(shard_size) < 1:
        raise DatagenError(f"--shard-size must be >= 1 (got {shard_size})")
    parse_overlap_mix(overlap_mix)  # fail on bad options before reading anything large
    test_spec = parse_test_scenes(test_scenes)
    views = read_views(data_dir)
    if max_translation is not None:
        check_positions(views, str(views_path))
    sel = select_pairs(views, max_translation=max_translation, min_translation=min_translation,
                       pairs_per_pano=pairs_per_pano, cross_pairs_per_pano=cross_pairs_per_pano,
                       overlap_mix=overlap_mix, test_pairs=test_pairs, test_scenes=test_scenes, seed=seed)
    rows = build_pairs(views, sel, shard_size=int(shard_size), seed=seed)

    params = {"max_translation": max_translation, "min_translation": min_translation,
              "pairs_per_pano": pairs_per_pano, "cross_pairs_per_pano": cross_pairs_per_pano,
              "overlap_mix": overlap_mix if isinstance(overlap_mix, str) else dict(overlap_mix),
              "test_pairs": int(test_pairs),
              "test_scenes": test_spec, "shard_size": int(shard_size), "seed": int(seed),
              "views_sha256": sha256_file(views_path)}
    shard_rel = sorted(set(rows["shard"].tolist()))
    old = manifest.read_dataset(data_dir).get("pair")
    existing = [f"{PAIRS_DIR}/{n}" for n in listdir(data_dir / PAIRS_DIR) if n.endswith(".tar")]
    same_plan = isinstance(old, dict) and not manifest.param_differences(old.get("params", {}), params)
    if not same_plan and (old or existing or (data_dir / PAIRS_PARQUET).exists()):
        if not overwrite:
            what = ("; ".join(manifest.param_differences(old.get("params", {}), params)[:3])
                    if isinstance(old, dict) else "pair shards of unknown origin")
            raise DatagenError(f"{data_dir}: already holds different pair data ({what}); "
                               "pass --overwrite to replace it")
    for rel in existing:  # stale shards (another plan, or names this plan no longer has)
        if not same_plan or rel not in shard_rel:
            remove(data_dir / rel)
    recorded = {s["path"]: s for s in (old or {}).get("shards", [])} if same_plan else {}

    for folder in (data_dir, data_dir / PAIRS_DIR):  # a killed run's temporaries: never merged
        remove_temporaries(folder)
    # mark the plan before writing, so an interrupted run's complete shards count on rerun
    section = {"status": "writing", "params": params, "shards": []}
    manifest.update_dataset(data_dir, "pair", section)

    units, done = [], {}
    sh = rows["shard"]
    cut = np.flatnonzero(np.r_[True, sh[1:] != sh[:-1], True]) if len(sh) else np.zeros(1, np.int64)
    by_shard = {str(sh[a]): range(a, b) for a, b in zip(cut[:-1], cut[1:])}  # rows are in shard order
    for rel in shard_rel:
        path = data_dir / rel
        if same_plan and path.exists():
            rec = recorded.get(rel)
            if rec and rec.get("size") == path.stat().st_size and rec.get("sha256") == sha256_file(path):
                done[rel] = rec  # unchanged since written: keep it (a damaged one is rewritten)
                continue
            if not rec:
                done[rel] = {"path": rel, "count": len(by_shard[rel]), "size": path.stat().st_size,
                             "sha256": sha256_file(path)}
                continue
        units.append((str(data_dir), rel, shard_columns(rows, views, by_shard[rel])))

    n_workers = ex.default_workers() if workers is None else max(1, int(workers))
    with Bar("pair shards", len(units), enabled=progress and bool(units), transient=True) as bar:
        for r in _map(write_pair_shard, units, n_workers, executor, ray_address, lambda r: bar.advance()):
            done[r["path"]] = r

    table = pairs_table(rows)
    manifest.write_table(data_dir / PAIRS_PARQUET, table, kind=PAIRS_KIND)
    counts = _counts(rows)
    shards = [dict(done[rel], split=rel.split("/")[-1].split("-")[0]) for rel in shard_rel]
    manifest.update_dataset(data_dir, "pair", {
        "status": "complete", "params": params, "counts": counts, "test_scenes": sel.test_scenes,
        "notes": sel.notes, "pairs_parquet_sha256": sha256_file(data_dir / PAIRS_PARQUET), "shards": shards})
    return PairSummary(str(data_dir), counts, len(rows["pair_id"]), len(units), len(shard_rel) - len(units),
                       sel.test_scenes, sel.notes, time.perf_counter() - t0)
