"""`datagen pair`: choose pairs, label them, write pair shards copied from the view shards by offset.

Outputs under DIR: `pairs/{train,test}-NNNNNN.tar` (samples `<pair_id>.img1.jpg`, `.img2.jpg`,
`.json`), `pairs.parquet` (labels + shard + index), and a `pair` section in dataset.json
(parameters, counts, notes, per-shard sha256/size/count). Image bytes are never decoded.
With store="index" no tar is written: pairs.parquet also carries where each view's JPEG lies.

The stage runs out of core as waves of units on the executor (datagen.pairs.units): scan and
partition views.parquet by row group, draw each spatial unit's pairs into key-range buckets,
shuffle each bucket, write each shard; the driver holds counts, never pairs or views.

Pairing reads only a finished render, and every view shard a pair shard copies from is checked
against the size and sha256 the render recorded, once per run, before anything is written.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from datagen import DatagenError, __version__
from datagen.runtime import executor as ex
from datagen import storage
from datagen.runtime import locks, seeding
from datagen.pairs import inputs as I
from datagen.pairs import units as U
from datagen.pairs.cells import CELL_FACTOR, HALO_FACTOR, pack
from datagen.geometry import OVERLAP_CLASSES
from datagen.pairs.cuts import KINDS, STRATA_BITS, plan_cuts
from datagen.pairs import work as W
from datagen.pairs.work import unit_environment
from datagen.pairs.select import (merge_stats, mix_targets, pair_params, parse_test_scenes, selection_notes,
                                  test_rule)
from datagen.runtime.progress import Bar
from datagen.shards import manifest
from datagen.shards.layout import PAIRS_DIR, PAIRS_KIND, PAIRS_PARQUET, SPLITS, VIEWS_PARQUET
from datagen.shards.tar import sha256_file, shard_name
from datagen.storage import listdir, remove, remove_temporaries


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
    unit_seconds: dict = field(default_factory=dict)  # summed over the pairing units: select, labels
    candidates: int = 0
    waves: dict = field(default_factory=dict)  # wave -> (units run, wall seconds)
    peaks: dict = field(default_factory=dict)  # wave -> (VmHWM, pairs, pid) of its unit with the highest peak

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


UNIT_VIEWS = 40_000       # views per pairing unit (core), ~0.5M candidate pairs at the defaults
BUCKET_PAIRS = 500_000    # candidate pairs per shuffle bucket
STORES = ("shards", "index")
STORE_DEFAULT = {"store": "shards"}  # params record the store only when it is not the default
INDEX_COLUMNS = ("view1_shard", "view1_offset", "view1_size", "view2_shard", "view2_offset", "view2_size")


def _map(fn, units, n_workers, executor, ray_address, label, progress, waves):
    t0 = time.perf_counter()
    with unit_environment(), Bar(label, len(units), enabled=progress and bool(units), transient=True) as bar:
        out = list(ex.map_units(fn, units, n_workers, on_done=lambda r: bar.advance(), executor=executor,
                                ray_address=ray_address))
    waves[label.split()[-1]] = (len(units), time.perf_counter() - t0)
    return out


def _shard_plan(n_split: dict, runs_n: list, data_dir, shard_size: int):
    """Each pair shard: (relpath, split, first position, [(run path, lo, hi)])."""
    plan = []
    for s, split in enumerate(SPLITS):
        spans, pos = [], 0  # (run path, row offset of this split in the run, first pos, n)
        for b, n in enumerate(runs_n):
            off = 0 if s == 0 else n["train"]
            spans.append((U.work_path(data_dir, "runs", b), off, pos, n[split]))
            pos += n[split]
        for i in range(-(-n_split[split] // shard_size)):
            lo, hi = i * shard_size, min((i + 1) * shard_size, n_split[split])
            slices = [(p, off + max(lo, p0) - p0, off + min(hi, p0 + m) - p0)
                      for p, off, p0, m in spans if m and p0 < hi and p0 + m > lo]
            plan.append((f"{PAIRS_DIR}/{shard_name(split, i)}", split, lo, slices))
    return plan


PARQUET_ROWS = 65536  # rows per row group of pairs.parquet: fixed, so its bytes never depend on the buckets


def _write_pairs_parquet(path, runs_n, data_dir, shard_size: int, store: str, run: str) -> dict:
    """Stream the runs into one pairs.parquet (train then test), one row group at a time."""
    from datagen import FORMAT_VERSION
    meta = {manifest.VERSION_KEY: str(FORMAT_VERSION).encode(), manifest.KIND_KEY: PAIRS_KIND.encode()}
    n_split = {s: sum(n[s] for n in runs_n) for s in SPLITS}
    counts, writer = np.zeros((2, 2, 3), np.int64), None
    with storage.atomic_write(path) as f:
        for _, split, lo, slices in _shard_plan(n_split, runs_n, data_dir, PARQUET_ROWS):
            rows = U.read_rows(slices)
            t = U.final_columns(rows, split, lo, shard_size, PAIRS_DIR, run)
            if store == "index":
                for j in "12":
                    t = t.append_column(f"view{j}_shard", rows.column(f"_src{j}"))
                    t = t.append_column(f"view{j}_offset", rows.column(f"_off{j}"))
                    t = t.append_column(f"view{j}_size", rows.column(f"_size{j}"))
            code = [rows.column(k).to_numpy().astype(np.int64) for k in ("_split", "_kind", "_cls")]
            counts += np.bincount((code[0] * 2 + code[1]) * 3 + code[2], minlength=12).reshape(2, 2, 3)
            if writer is None:
                writer = pq.ParquetWriter(f, t.schema.with_metadata(meta), compression="zstd")
            writer.write_table(t.replace_schema_metadata(meta), row_group_size=PARQUET_ROWS)
        if writer is None:  # no pair at all: an empty table of the same columns
            empty = U.final_columns(_empty_labels(), "train", 0, shard_size, PAIRS_DIR, run)
            writer = pq.ParquetWriter(f, empty.schema.with_metadata(meta), compression="zstd")
            writer.write_table(empty.replace_schema_metadata(meta))
        writer.close()
    return {split: {kind: dict(zip(OVERLAP_CLASSES, counts[s, k].tolist())) for k, kind in enumerate(KINDS)}
            for s, split in enumerate(SPLITS)}


def _empty_labels() -> pa.Table:
    from datagen.pairs.labels import LABEL_COLUMNS
    from datagen.shards.index import CRC_COLUMNS
    cols = {}
    for n in (*LABEL_COLUMNS, *CRC_COLUMNS):
        if n in ("rotation", "translation"):
            cols[n] = pa.array([], pa.list_(pa.float64()))
        elif n.endswith(("_bin", "_crc32")):
            cols[n] = pa.array([], pa.int64())
        elif n.endswith(("_deg", "_m")):
            cols[n] = pa.array([], pa.float64())
        else:
            cols[n] = pa.array([], pa.string())
    return pa.table(cols)


@locks.locks_output("data_dir", command="pair", option="DIR")
def pair_dataset(data_dir, *, max_translation=None, min_translation=None, pairs_per_pano=None,
                 cross_pairs_per_pano=None, overlap_mix="natural", test_pairs=1000, test_scenes=None,
                 shard_size=1000, seed=0, workers=None, overwrite=False, executor="local", ray_address=None,
                 progress=True, store="shards", unit_views=UNIT_VIEWS, bucket_pairs=BUCKET_PAIRS) -> PairSummary:
    """Pair the views of DIR (written by `datagen render`) into pair shards and pairs.parquet."""
    t0 = time.perf_counter()
    seed, workers = seeding.check_seed(seed), ex.check_workers(workers)
    ex.check_executor(executor, ray_address)
    data_dir = storage.path(data_dir)  # a Path, or a UrlPath for s3://... (blank paths: the output lock refuses them)
    views_path = data_dir / VIEWS_PARQUET
    if int(shard_size) < 1:
        raise DatagenError(f"--shard-size must be >= 1 (got {shard_size})")
    if store not in STORES:
        raise DatagenError(f"--store {store!r}: expected one of {', '.join(STORES)}")
    pp = pair_params(max_translation=max_translation, min_translation=min_translation,
                     pairs_per_pano=pairs_per_pano, cross_pairs_per_pano=cross_pairs_per_pano,
                     overlap_mix=overlap_mix, test_pairs=test_pairs, seed=seed)  # bad options: before reading
    test_spec = parse_test_scenes(test_scenes)
    if not views_path.exists():
        raise DatagenError(f"{views_path}: does not exist (run `datagen render` first)")
    doc = manifest.read_dataset(data_dir)
    sizes, row0 = I.plan_views(views_path)
    unfinished = manifest.unfinished_stage(doc, "render")
    if unfinished:
        raise DatagenError(f"{manifest.dataset_path(data_dir)}: {unfinished}")
    n_workers = ex.default_workers() if workers is None else workers
    waves: dict = {}  # wave -> (units run, wall seconds)
    run = dict(n_workers=n_workers, executor=executor, ray_address=ray_address, progress=progress, waves=waves)
    width = None if max_translation is None else CELL_FACTOR * float(max_translation)
    halo = 0.0 if max_translation is None else HALO_FACTOR * float(max_translation)

    # 1. scan: cells, scenes, checks
    scans = _map(U.scan, [(str(views_path), i, width) for i in range(len(sizes))], label="pair scan", **run)
    if max_translation is not None:
        I.check_scan(scans, views_path)
    notes: list[str] = []
    scene_keys = np.unique(np.concatenate([s["scenes"] for s in scans] or [np.zeros(0, np.uint64)]))
    rule = test_rule(scene_keys, test_scenes, pp, notes)
    cell_ids, inv = np.unique(np.concatenate([s["cells"] for s in scans] or [np.zeros(0, np.uint64)]),
                              return_inverse=True)
    cell_n = np.bincount(inv, weights=np.concatenate([s["counts"] for s in scans] or [np.zeros(0)]),
                         minlength=len(cell_ids)).astype(np.int64)
    bounds = pack(cell_ids, cell_n, int(unit_views))
    n_views = sum(s["views"] for s in scans)
    k = n_views / max(1, sum(s["panos"] for s in scans))  # views per panorama
    per_view = (5 if pairs_per_pano is None else pairs_per_pano / k) + (
        0 if max_translation is None else 5 if cross_pairs_per_pano is None else cross_pairs_per_pano / (2 * k))
    est = n_views * per_view * pp.factor
    bits = min(STRATA_BITS, int(max(0, np.ceil(np.log2(max(1.0, est / max(1, int(bucket_pairs))))))))
    del scans  # the driver keeps counts only

    params = {"max_translation": max_translation, "min_translation": min_translation,
              "pairs_per_pano": pairs_per_pano, "cross_pairs_per_pano": cross_pairs_per_pano,
              "overlap_mix": overlap_mix if isinstance(overlap_mix, str) else dict(overlap_mix),
              "test_pairs": int(test_pairs), "test_scenes": test_spec, "shard_size": int(shard_size),
              "seed": int(seed), "views_sha256": sha256_file(views_path)}
    if store != "shards":
        params["store"] = store
    # in every row and sample, so a reader sees a re-pair under it; the store moves bytes, not samples
    token = manifest.run_token(params, ignore=("store",))
    old = doc.get("pair")
    existing = [f"{PAIRS_DIR}/{n}" for n in listdir(data_dir / PAIRS_DIR) if n.endswith(".tar")]
    same_plan = isinstance(old, dict) and not manifest.param_differences(old.get("params", {}), params, STORE_DEFAULT)
    if not same_plan and (old or existing or (data_dir / PAIRS_PARQUET).exists()):
        if not overwrite:
            what = ("; ".join(manifest.param_differences(old.get("params", {}), params, STORE_DEFAULT)[:3])
                    if isinstance(old, dict) else "pair shards of unknown origin")
            raise DatagenError(f"{data_dir}: already holds different pair data ({what}); "
                               "pass --overwrite to replace it")

    # the work folder belongs to one plan: another plan's is removed, a killed run's temporaries too
    storage.refuse_link(data_dir / PAIRS_DIR)
    work = storage.path(W.open_work_folder(data_dir))
    locks.also_clean(work)  # it may lie outside DIR (pairs.work linked to a scratch disk)
    plan_doc = {"params": params, "units": len(bounds), "bits": bits, "groups": len(sizes),
                "unit_views": int(unit_views), "bucket_pairs": int(bucket_pairs), "datagen_version": __version__}
    plan_path = work / W.PLAN
    if work.exists() and (not plan_path.exists() or manifest.read_json(plan_path) != json.loads(manifest.json_bytes(plan_doc))):
        storage.remove_tree(work)
    if not plan_path.exists():
        manifest.write_json(plan_path, plan_doc)
    stamp = W.plan_stamp(work)  # every work file carries it: one of another plan is redone, never taken
    for sub in W.FILE_KINDS:
        remove_temporaries(work / sub)

    # 2. partition views by unit, 3. draw each unit's candidates into buckets
    todo = [(str(views_path), i, int(row0[i]), bounds, width, halo, U.work_path(data_dir, "cells", i))
            for i in range(len(sizes)) if not W.complete(U.work_path(data_dir, "cells", i), stamp)]
    _map(U.partition, todo, label="pair partition", **run)
    out = [U.work_path(data_dir, "buckets", u) for u in range(len(bounds))]
    todo = [(str(data_dir), u, len(sizes), pp, rule, bits, out[u]) for u in range(len(bounds))
            if not W.complete(out[u], stamp)]
    peaks = {"draw": max(((r["vm_hwm"], r["candidates"], r["pid"]) for r in _map(U.draw, todo, label="pair units",
                                                                                  **run)), default=(0, 0, 0))}
    counts = np.zeros((1 << STRATA_BITS, 2, 2, 3), np.int64)
    stats: dict = {}
    test_list: set = set()
    unit_seconds = {"select": 0.0, "labels": 0.0}
    n_candidates = 0
    for path in out:
        r = U.unit_result(path)
        n_candidates += r["candidates"]
        for k in unit_seconds:
            unit_seconds[k] += r["seconds"][k]
        counts += np.asarray(r["counts"], np.int64)
        stats = merge_stats(stats, r["stats"])
        test_list.update(r["test_scenes"])
    keep = plan_cuts(counts, mix_targets(stats, pp), pp.weight_map,
                     pp.test_pairs, pp.mix, notes, seed)
    notes += selection_notes(stats, keep, pp, rule)
    keep = keep.reshape(1 << bits, -1, 2, 2, 3)  # bucket, its strata, split, kind, class

    # 4. shuffle each bucket
    runs = [U.work_path(data_dir, "runs", b) for b in range(1 << bits)]
    todo = [(str(data_dir), b, bits, len(bounds), keep[b].tolist(), seed, runs[b]) for b in range(1 << bits)
            if not W.complete(runs[b], stamp)]
    peaks["shuffle"] = max(((r["vm_hwm"], r["rows"], r["pid"]) for r in _map(U.shuffle, todo, label="pair shuffle",
                                                                             **run)), default=(0, 0, 0))
    runs_n = [{"train": int(keep[b, :, 0].sum()), "test": int(keep[b, :, 1].sum())} for b in range(1 << bits)]
    n_split = {s: sum(n[s] for n in runs_n) for s in SPLITS}
    plan = _shard_plan(n_split, runs_n, str(data_dir), int(shard_size))
    shard_rel = [p[0] for p in plan]

    # 5. pair shards: a shard of this plan that is unchanged since written is kept
    recorded = {s["path"]: s for s in (old or {}).get("shards", [])} if same_plan else {}
    todo, done = [], {}
    for rel, split, lo, slices in (plan if store == "shards" else []):
        path = data_dir / rel
        if same_plan and path.exists():
            rec = recorded.get(rel)
            if rec and rec.get("size") == path.stat().st_size and rec.get("sha256") == sha256_file(path):
                done[rel] = rec  # a damaged one is rewritten
                continue
            if not rec:
                done[rel] = {"path": rel, "count": sum(h - l for _, l, h in slices), "size": path.stat().st_size,
                             "sha256": sha256_file(path)}
                continue
        todo.append((str(data_dir), rel, split, lo, int(shard_size), PAIRS_DIR, token, slices))
    # before anything changes: the view shards these pair shards copy from are as rendered
    used: set = set()
    if store == "index" or (todo and len(todo) == len(plan)):  # every view shard any pair points at
        for path in runs:
            used.update(U.unit_result(path)["view_shards"])
    for unit in (todo if len(todo) < len(plan) else []):  # a resume: only what the rest copies from
        rows = U.read_rows(unit[-1])
        for j in "12":
            used.update(pc.unique(rows.column(f"_src{j}")).to_pylist())
    I.check_view_shards(data_dir, sorted(used), doc["render"], n_workers, digest=store == "shards")
    for rel in existing:  # stale shards (another plan or store, or names this plan no longer has)
        if not same_plan or rel not in shard_rel or store != "shards":
            remove(data_dir / rel)
    for folder in (data_dir, data_dir / PAIRS_DIR):  # a killed run's temporaries: never merged
        remove_temporaries(folder)
    # mark the plan before writing, so an interrupted run's complete shards count on rerun
    manifest.update_dataset(data_dir, "pair", {"status": "writing", "params": params, "run": token, "shards": []})
    for r in _map(U.write_shard_unit, todo, label="pair shards", **run):
        done[r["path"]] = r

    t1 = time.perf_counter()
    counts_out = _write_pairs_parquet(data_dir / PAIRS_PARQUET, runs_n, str(data_dir), int(shard_size), store, token)
    waves["parquet"] = (1, time.perf_counter() - t1)
    shards = [dict(done[rel], split=rel.split("/")[-1].split("-")[0]) for rel in shard_rel if rel in done]
    section = {"status": "complete", "params": params, "run": token, "counts": counts_out,
               "test_scenes": sorted(test_list),
               "notes": notes, "pairs_parquet_sha256": sha256_file(data_dir / PAIRS_PARQUET), "shards": shards}
    if pp.weight_map is not None:  # the shares every split and kind holds: verify checks the counts
        section["mix_weights"] = pp.weight_map
    if store == "index":  # what the loader checks the view shards against before reading them by offset
        section["planned_shards"] = len(shard_rel)
        render_rec = {r["path"]: r for r in doc["render"].get("shards", [])}
        section["view_shards"] = [{k: render_rec[rel][k] for k in ("path", "size", "sha256")} for rel in sorted(used)]
    manifest.update_dataset(data_dir, "pair", section)
    W.remove_work_folder(data_dir)
    total = sum(n_split.values())
    return PairSummary(str(data_dir), counts_out, total, len(todo), len(shards) - len(todo),
                       sorted(test_list), notes, time.perf_counter() - t0, unit_seconds, n_candidates, waves, peaks)
