"""`datagen pair`: choose pairs, label them, write pair shards copied from the view shards by offset.

Outputs under DIR: `pairs/{train,test}-NNNNNN.tar` (samples `<pair_id>.img1.jpg`, `.img2.jpg`,
`.json`), `pairs.parquet/part-NNNNN.parquet` (labels + shard + index; datagen.shards.pairs), and a
`pair` section in dataset.json (parameters, counts, notes, per-shard and per-part sha256/size).
Image bytes are never decoded. With store="index" no tar is written: pairs.parquet also carries
where each view's JPEG lies.

The stage runs out of core as waves of units on the executor (datagen.pairs.units, .outputs):
scan and partition views.parquet by row group, draw each spatial unit's pairs into key-range
buckets, shuffle each bucket, write each shard and each part of pairs.parquet; the driver holds
counts, never pairs or views.

Pairing reads only a finished render, and every view shard a pair shard copies from is checked
against the size and sha256 the render recorded, once per run, before anything is written
(`check_view_shards`; the index store, which reads no image byte, checks sizes).
"""
from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import pyarrow.compute as pc

from datagen import DatagenError, __version__, storage
from datagen.pairs import work
from datagen.pairs.cells import CELL_FACTOR, HALO_FACTOR, pack
from datagen.pairs.cuts import STRATA_BITS, merge_stats, plan_run
from datagen.pairs.options import STORE_DEFAULT, check_output_options, pair_params, parse_test_scenes
from datagen.pairs.outputs import RunSpans, read_rows, write_part_unit, write_shard_unit
from datagen.pairs.split import test_rule
from datagen.pairs.units import draw, partition, scan, shuffle, views_file
from datagen.runtime import executor as ex
from datagen.runtime import locks, seeding
from datagen.runtime.progress import Bar
from datagen.shards import manifest
from datagen.shards.layout import PAIRS_DIR, PAIRS_PARQUET, SPLITS, VIEW_COLUMNS, VIEWS_KIND, VIEWS_PARQUET
from datagen.shards.pairs import PART_NAME, PART_ROWS, counts_doc, folder_sha256, part_plan, shard_plan, single_file
from datagen.shards.tar import sha256_file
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


def _map(fn, units, n_workers, executor, ray_address, label, progress, waves, pool=None):
    t0 = time.perf_counter()
    with work.unit_environment(), Bar(label, len(units), enabled=progress and bool(units), transient=True) as bar:
        out = list(ex.map_units(fn, units, n_workers, on_done=lambda r: bar.advance(), executor=executor,
                                ray_address=ray_address, pool=pool))
    waves[label.split()[-1]] = (len(units), time.perf_counter() - t0)
    return out


# --- what the stage checks of its inputs ---

def plan_views(views_path):
    """views.parquet's row groups (sizes, first rows), after checking its stamp and columns."""
    pf = views_file(views_path)
    manifest.check_table_version(views_path, pf.schema_arrow.empty_table(), kind=VIEWS_KIND)
    missing = [c for c in VIEW_COLUMNS if c not in pf.schema_arrow.names]
    if missing:
        raise DatagenError(f"{views_path}: missing column(s) {', '.join(missing)}")
    sizes = [pf.metadata.row_group(i).num_rows for i in range(pf.num_row_groups)]
    return sizes, np.r_[0, np.cumsum(sizes)[:-1]].astype(np.int64)


def check_scan(scans, views_path) -> None:
    """--max-translation: every panorama has a position (the scan counted those without)."""
    bad = sum(s["bad_views"] for s in scans)
    if bad and bad == sum(s["views"] for s in scans):
        raise DatagenError(f"{views_path}: no panorama has a position (east_m/north_m/up_m are NaN); "
                           "--max-translation needs positions in the catalog")
    if bad:
        first = next(s["bad_first"] for s in scans if s["bad_first"] is not None)
        raise DatagenError(f"{views_path}: panorama {first!r} has no position (NaN), "
                           f"{sum(s['bad_panos'] for s in scans)} panorama(s) in all; "
                           "--max-translation needs a position for every panorama")


def check_view_shards(data_dir, shards: list[str], render: dict, workers: int = 1, digest: bool = True) -> None:
    """Each view shard still has the size and sha256 `datagen render` recorded, or a DatagenError.
    Without `digest` (the index store, which reads no image byte) the size only.

    Done once per run in the driver: every pair shard copies from nearly every view shard (the
    pairs are globally shuffled), so hashing in the workers would hash each view shard once per
    pair shard. Hashing runs on threads (hashlib and file reads release the GIL).
    """
    recorded = {s.get("path"): s for s in render.get("shards", []) if isinstance(s, dict)}
    for rel in shards:
        storage.check_relpath(rel, "view shard", storage.join(data_dir, "views.parquet"))
        path = storage.join(data_dir, rel)
        rec = recorded.get(rel)
        if rec is None or rec.get("size") is None or not rec.get("sha256"):
            raise DatagenError(f"{path}: no size/sha256 recorded for it in dataset.json's render section; "
                               "rerun datagen render")
        if not storage.exists(path):
            raise DatagenError(f"{path}: missing since render; rerun datagen render")
        got = storage.size(path)
        if got != rec["size"]:
            raise DatagenError(f"{path}: changed since render: {got} bytes, dataset.json records "
                               f"{rec['size']}; rerun datagen render")
    if not digest:
        return
    with ThreadPoolExecutor(max(1, min(workers, len(shards)))) as pool:
        digests = list(pool.map(lambda rel: sha256_file(storage.join(data_dir, rel)), shards))
    for rel, digest in zip(shards, digests):  # the first bad one in shard order: the same line every run
        if digest != recorded[rel]["sha256"]:
            raise DatagenError(f"{storage.join(data_dir, rel)}: changed since render: sha256 differs; "
                               "rerun datagen render")


def check_pairs_folder(path) -> None:
    """DIR/pairs.parquet may be missing, a file (the single-file layout, replaced) or a folder of parts
    (never a link); a folder holding anything else is refused: readers of the folder would read it."""
    storage.refuse_link(path)
    if single_file(path):
        return
    foreign = [n for n in listdir(path) if not PART_NAME.fullmatch(n)]
    if foreign:
        raise DatagenError(f"{path}: holds {foreign[0]!r}, not a part of pairs.parquet (part-NNNNN.parquet); "
                           "move it away, then rerun")


@locks.locks_output("data_dir", command="pair", option="DIR")
def pair_dataset(data_dir, *, max_translation=None, min_translation=None, pairs_per_pano=None,
                 cross_pairs_per_pano=None, overlap_mix="natural", overlap_by="angle", overlap_thresholds=None,
                 test_pairs=1000, test_scenes=None, shard_size=1000, seed=0, workers=None, overwrite=False,
                 executor="local", ray_address=None, progress=True, store="shards", unit_views=UNIT_VIEWS,
                 bucket_pairs=BUCKET_PAIRS) -> PairSummary:
    """Pair the views of DIR (written by `datagen render`) into pair shards and pairs.parquet."""
    t0 = time.perf_counter()
    seed, workers = seeding.check_seed(seed), ex.check_workers(workers)
    ex.check_executor(executor, ray_address)
    data_dir = storage.path(data_dir)  # a Path, or a UrlPath for s3://... (blank paths: the output lock refuses them)
    views_path = data_dir / VIEWS_PARQUET
    check_output_options(shard_size, store)
    pp = pair_params(max_translation=max_translation, min_translation=min_translation,
                     pairs_per_pano=pairs_per_pano, cross_pairs_per_pano=cross_pairs_per_pano,
                     overlap_mix=overlap_mix, overlap_by=overlap_by, overlap_thresholds=overlap_thresholds,
                     test_pairs=test_pairs, seed=seed)  # bad options: before reading
    test_spec = parse_test_scenes(test_scenes)
    if not views_path.exists():
        raise DatagenError(f"{views_path}: does not exist (run `datagen render` first)")
    doc = manifest.read_dataset(data_dir)
    sizes, row0 = plan_views(views_path)
    unfinished = manifest.unfinished_stage(doc, "render")
    if unfinished:
        raise DatagenError(f"{manifest.dataset_path(data_dir)}: {unfinished}")
    n_workers = ex.default_workers() if workers is None else workers
    # one pool for every wave: its workers start once; they take the pair units' allocator settings
    with work.unit_environment(), ex.LocalPool(n_workers) as pool:
        waves: dict = {}  # wave -> (units run, wall seconds)
        run = dict(n_workers=n_workers, executor=executor, ray_address=ray_address, progress=progress, waves=waves,
                   pool=pool)
        width = None if max_translation is None else CELL_FACTOR * float(max_translation)
        halo = 0.0 if max_translation is None else HALO_FACTOR * float(max_translation)

        # 1. scan: cells, scenes, checks
        scans = _map(scan, [(str(views_path), i, width) for i in range(len(sizes))], label="pair scan", **run)
        if max_translation is not None:
            check_scan(scans, views_path)
        notes: list[str] = []
        rule = test_rule(np.unique(np.concatenate([s["scenes"] for s in scans] or [np.zeros(0, np.uint64)])),
                         test_scenes, pp, notes)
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
        if pp.thresholds is not None:  # recorded only off the default, so the angle rule's params (and token) stay
            params["overlap_by"] = "fraction"
            params["overlap_thresholds"] = dict(zip(("large", "none"), pp.thresholds))
        if store != "shards":
            params["store"] = store
        # in every row and sample, so a reader sees a re-pair under it; the store moves bytes, not samples
        token = manifest.run_token(params, ignore=("store",))
        old = doc.get("pair")
        existing = [f"{PAIRS_DIR}/{n}" for n in listdir(data_dir / PAIRS_DIR) if n.endswith(".tar")]
        same_plan = isinstance(old, dict) and not manifest.param_differences(old.get("params", {}), params,
                                                                             STORE_DEFAULT)
        if not same_plan and (old or existing or (data_dir / PAIRS_PARQUET).exists()):
            if not overwrite:
                what = ("; ".join(manifest.param_differences(old.get("params", {}), params, STORE_DEFAULT)[:3])
                        if isinstance(old, dict) else "pair shards of unknown origin")
                raise DatagenError(f"{data_dir}: already holds different pair data ({what}); "
                                   "pass --overwrite to replace it")

        # the work folder belongs to one plan: another plan's is removed, a killed run's temporaries too
        storage.refuse_link(data_dir / PAIRS_DIR)
        check_pairs_folder(data_dir / PAIRS_PARQUET)
        folder = storage.path(work.open_work_folder(data_dir))
        locks.also_clean(folder)  # it may lie outside DIR (pairs.work linked to a scratch disk)
        plan_doc = {"params": params, "units": len(bounds), "bits": bits, "groups": len(sizes),
                    "unit_views": int(unit_views), "bucket_pairs": int(bucket_pairs), "datagen_version": __version__}
        plan_path = folder / work.PLAN
        if folder.exists() and (not plan_path.exists()
                                or manifest.read_json(plan_path) != json.loads(manifest.json_bytes(plan_doc))):
            storage.remove_tree(folder)
        if not plan_path.exists():
            manifest.write_json(plan_path, plan_doc)
        stamp = work.plan_stamp(folder)  # every work file carries it: one of another plan is redone, never taken
        for sub in work.FILE_KINDS:
            remove_temporaries(folder / sub)

        # 2. partition views by unit, 3. draw each unit's candidates into buckets
        todo = [(str(views_path), i, int(row0[i]), bounds, width, halo, work.work_path(data_dir, "cells", i))
                for i in range(len(sizes)) if not work.complete(work.work_path(data_dir, "cells", i), stamp)]
        _map(partition, todo, label="pair partition", **run)
        out = [work.work_path(data_dir, "buckets", u) for u in range(len(bounds))]
        todo = [(str(data_dir), u, len(sizes), pp, rule, bits, out[u]) for u in range(len(bounds))
                if not work.complete(out[u], stamp)]
        peaks = {"draw": max(((r["vm_hwm"], r["candidates"], r["pid"]) for r in _map(draw, todo, label="pair units",
                                                                                      **run)), default=(0, 0, 0))}
        counts = np.zeros((1 << STRATA_BITS, 2, 2, pp.classes), np.int64)
        stats: dict = {}
        test_list: set = set()
        unit_seconds = {"select": 0.0, "labels": 0.0}
        n_candidates = 0
        for path in out:
            r = work.unit_result(path)
            n_candidates += r["candidates"]
            for k in unit_seconds:
                unit_seconds[k] += r["seconds"][k]
            counts += r["counts"]
            stats = merge_stats(stats, r["stats"])
            test_list.update(r["test_scenes"])
        # bucket, its strata, split, kind, class (overlap class or angle bin)
        keep = plan_run(counts, stats, pp, rule, notes).reshape(1 << bits, -1, 2, 2, pp.classes)

        # 4. shuffle each bucket
        runs = [work.work_path(data_dir, "runs", b) for b in range(1 << bits)]
        todo = [(str(data_dir), b, bits, len(bounds), keep[b], seed, runs[b]) for b in range(1 << bits)
                if not work.complete(runs[b], stamp)]
        peaks["shuffle"] = max(((r["vm_hwm"], r["rows"], r["pid"]) for r in _map(shuffle, todo, label="pair shuffle",
                                                                                 **run)), default=(0, 0, 0))
        runs_n = [{"train": int(keep[b, :, 0].sum()), "test": int(keep[b, :, 1].sum())} for b in range(1 << bits)]
        n_split = {s: sum(n[s] for n in runs_n) for s in SPLITS}
        spans = RunSpans(str(data_dir), runs_n)
        plan = [(p.rel, p.split, p.pos0, spans.slices(p.split, p.pos0, p.pos0 + p.count))
                for p in shard_plan(n_split, int(shard_size))]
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
            todo.append((str(data_dir), rel, split, lo, int(shard_size), token, slices))
        # before anything changes: the view shards these pair shards copy from are as rendered
        used: set = set()
        if store == "index" or (todo and len(todo) == len(plan)):  # every view shard any pair points at
            for path in runs:
                used.update(work.unit_result(path)["view_shards"])
        for unit in (todo if len(todo) < len(plan) else []):  # a resume: only what the rest copies from
            rows = read_rows(unit[-1])
            for j in "12":
                used.update(pc.unique(rows.column(f"view{j}_shard")).to_pylist())
        check_view_shards(data_dir, sorted(used), doc["render"], n_workers, digest=store == "shards")
        # mark the plan before anything in the folder changes: a loader reading it sees the new run (and
        # stops) before a shard goes, and an interrupted run's complete shards count on rerun
        manifest.update_dataset(data_dir, "pair", {"status": "writing", "params": params, "run": token, "shards": []})
        for rel in existing:  # stale shards (another plan or store, or names this plan no longer has)
            if not same_plan or rel not in shard_rel or store != "shards":
                remove(data_dir / rel)
        for folder in (data_dir, data_dir / PAIRS_DIR):  # a killed run's temporaries: never merged
            remove_temporaries(folder)
        for r in _map(write_shard_unit, todo, label="pair shards", **run):
            done[r["path"]] = r

        # 6. the parts of pairs.parquet (a single-file one of an earlier datagen is replaced)
        pairs_path = data_dir / PAIRS_PARQUET
        if single_file(pairs_path):
            remove(pairs_path)
        remove_temporaries(pairs_path)
        parts = part_plan(n_split)
        # a few rows are written sooner in the driver than by a pool that has to start (the bytes are
        # the same either way)
        part_run = run if sum(n_split.values()) > PART_ROWS else dict(run, n_workers=1)
        written = _map(write_part_unit, [(str(data_dir), p.rel, spans.groups(p), int(shard_size), token, store)
                                         for p in parts], label="pair parquet", **part_run)
        for name in listdir(pairs_path):  # parts of an earlier run with more rows
            if f"{PAIRS_PARQUET}/{name}" not in {p.rel for p in parts}:
                remove(pairs_path / name)
        counts_out = counts_doc(np.sum([r["counts"] for r in written], axis=0))
        records = [{k: r[k] for k in ("path", "rows", "size", "sha256")} for r in written]
        shards = [dict(done[rel], split=rel.split("/")[-1].split("-")[0]) for rel in shard_rel if rel in done]
        section = {"status": "complete", "params": params, "run": token, "counts": counts_out,
                   "test_scenes": sorted(test_list), "notes": notes,
                   "pairs_parquet": {"rows": sum(r["rows"] for r in records), "sha256": folder_sha256(records),
                                     "parts": records}, "shards": shards}
        if pp.weight_map is not None:  # the shares every split and kind holds: verify checks the counts
            section["mix_weights"] = pp.weight_map
        if store == "index":  # what the loader checks the view shards against before reading them by offset
            section["planned_shards"] = len(shard_rel)
            render_rec = {r["path"]: r for r in doc["render"].get("shards", [])}
            section["view_shards"] = [{k: render_rec[rel][k] for k in ("path", "size", "sha256")}
                                      for rel in sorted(used)]
        manifest.update_dataset(data_dir, "pair", section)
        work.remove_work_folder(data_dir)
        total = sum(n_split.values())
        return PairSummary(str(data_dir), counts_out, total, len(todo), len(shards) - len(todo),
                           sorted(test_list), notes, time.perf_counter() - t0, unit_seconds, n_candidates, waves, peaks)
