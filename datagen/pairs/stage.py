"""`datagen pair`: choose pairs, label them, write pair shards copied from the view shards by offset.

Outputs under DIR: `pairs/{train,test}-NNNNNN.tar` (samples `<pair_id>.img1.jpg`, `.img2.jpg`,
`.json`), `pairs.parquet` (labels + shard + index), and a `pair` section in dataset.json
(parameters, counts, notes, per-shard sha256/size/count). Image bytes are never decoded.

Pairing reads only a finished render, and every view shard a pair shard copies from is checked
against the size and sha256 the render recorded, once per run, before anything is written.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from datagen import DatagenError
from datagen import executor as ex
from datagen import locks, seeding, storage
from datagen.pairs.select import parse_overlap_mix, parse_test_scenes, select_pairs
from datagen.pairs.table import (build_pairs, count_pairs, pairs_table, shard_columns, shard_ranges,
                                 write_pair_shard)
from datagen.progress import Bar
from datagen.shards import manifest
from datagen.shards.layout import PAIRS_DIR, PAIRS_KIND, PAIRS_PARQUET, VIEWS_PARQUET
from datagen.shards.manifest import read_views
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


def check_view_shards(data_dir, shards: list[str], render: dict, workers: int = 1) -> None:
    """Each view shard still has the size and sha256 `datagen render` recorded, or a DatagenError.

    Done once per run in the driver: every pair shard copies from nearly every view shard (the
    pairs are globally shuffled), so hashing in the workers would hash each view shard once per
    pair shard. Hashing runs on threads (hashlib and file reads release the GIL).
    """
    recorded = {s.get("path"): s for s in render.get("shards", []) if isinstance(s, dict)}
    for rel in shards:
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
    with ThreadPoolExecutor(max(1, min(workers, len(shards)))) as pool:
        digests = list(pool.map(lambda rel: sha256_file(storage.join(data_dir, rel)), shards))
    for rel, digest in zip(shards, digests):  # the first bad one in shard order: the same line every run
        if digest != recorded[rel]["sha256"]:
            raise DatagenError(f"{storage.join(data_dir, rel)}: changed since render: sha256 differs; "
                               "rerun datagen render")


@locks.locks_output("data_dir", command="pair", option="DIR")
def pair_dataset(data_dir, *, max_translation=None, min_translation=None, pairs_per_pano=None,
                 cross_pairs_per_pano=None, overlap_mix="natural", test_pairs=1000, test_scenes=None,
                 shard_size=1000, seed=0, workers=None, overwrite=False, executor="local", ray_address=None,
                 progress=True) -> PairSummary:
    """Pair the views of DIR (written by `datagen render`) into pair shards and pairs.parquet."""
    t0 = time.perf_counter()
    seed, workers = seeding.check_seed(seed), ex.check_workers(workers)
    ex.check_executor(executor, ray_address)
    data_dir = storage.path(storage.check_output_path(data_dir, "DIR"))  # a Path, or a UrlPath for s3://...
    views_path = data_dir / VIEWS_PARQUET
    if int(shard_size) < 1:
        raise DatagenError(f"--shard-size must be >= 1 (got {shard_size})")
    parse_overlap_mix(overlap_mix)  # fail on bad options before reading anything large
    test_spec = parse_test_scenes(test_scenes)
    views = read_views(data_dir)
    doc = manifest.read_dataset(data_dir)
    unfinished = manifest.unfinished_stage(doc, "render")
    if unfinished:
        raise DatagenError(f"{manifest.dataset_path(data_dir)}: {unfinished}")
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
    old = doc.get("pair")
    existing = [f"{PAIRS_DIR}/{n}" for n in listdir(data_dir / PAIRS_DIR) if n.endswith(".tar")]
    same_plan = isinstance(old, dict) and not manifest.param_differences(old.get("params", {}), params)
    if not same_plan and (old or existing or (data_dir / PAIRS_PARQUET).exists()):
        if not overwrite:
            what = ("; ".join(manifest.param_differences(old.get("params", {}), params)[:3])
                    if isinstance(old, dict) else "pair shards of unknown origin")
            raise DatagenError(f"{data_dir}: already holds different pair data ({what}); "
                               "pass --overwrite to replace it")
    recorded = {s["path"]: s for s in (old or {}).get("shards", [])} if same_plan else {}

    # which shards to write: a shard of this plan that is unchanged since written is kept
    by_shard = shard_ranges(rows)
    todo, done = [], {}
    for rel in shard_rel:
        path = data_dir / rel
        if same_plan and path.exists():
            rec = recorded.get(rel)
            if rec and rec.get("size") == path.stat().st_size and rec.get("sha256") == sha256_file(path):
                done[rel] = rec  # a damaged one is rewritten
                continue
            if not rec:
                done[rel] = {"path": rel, "count": len(by_shard[rel]), "size": path.stat().st_size,
                             "sha256": sha256_file(path)}
                continue
        todo.append(rel)
    n_workers = ex.default_workers() if workers is None else workers
    # before anything changes: the view shards these pair shards copy from are as rendered
    used = set()
    for rel in todo:
        r = by_shard[rel]
        used.update(views["shard"][rows["_row1"][r.start:r.stop]].tolist())
        used.update(views["shard"][rows["_row2"][r.start:r.stop]].tolist())
    check_view_shards(data_dir, sorted(used), doc["render"], n_workers)

    for rel in existing:  # stale shards (another plan, or names this plan no longer has)
        if not same_plan or rel not in shard_rel:
            remove(data_dir / rel)
    for folder in (data_dir, data_dir / PAIRS_DIR):  # a killed run's temporaries: never merged
        remove_temporaries(folder)
    # mark the plan before writing, so an interrupted run's complete shards count on rerun
    manifest.update_dataset(data_dir, "pair", {"status": "writing", "params": params, "shards": []})

    units = [(str(data_dir), rel, shard_columns(rows, views, by_shard[rel])) for rel in todo]
    with Bar("pair shards", len(units), enabled=progress and bool(units), transient=True) as bar:
        for r in ex.map_units(write_pair_shard, units, n_workers, on_done=lambda r: bar.advance(),
                              executor=executor, ray_address=ray_address):
            done[r["path"]] = r

    manifest.write_table(data_dir / PAIRS_PARQUET, pairs_table(rows), kind=PAIRS_KIND)
    counts = count_pairs(rows)
    shards = [dict(done[rel], split=rel.split("/")[-1].split("-")[0]) for rel in shard_rel]
    manifest.update_dataset(data_dir, "pair", {
        "status": "complete", "params": params, "counts": counts, "test_scenes": sel.test_scenes,
        "notes": sel.notes, "pairs_parquet_sha256": sha256_file(data_dir / PAIRS_PARQUET), "shards": shards})
    return PairSummary(str(data_dir), counts, len(rows["pair_id"]), len(units), len(shard_rel) - len(units),
                       sel.test_scenes, sel.notes, time.perf_counter() - t0)
