"""The pair stage's work units (each a pure function of its arguments and input files), and the
same units run in process on one table.

    scan       one row group of views.parquet -> cell counts, scene keys, view shards (no file)
    partition  one row group -> WORK/cells/part-R.arrow, one record batch per pairing unit
               (its core views and the halo views it needs)
    draw       one pairing unit -> WORK/buckets/unit-U.arrow: candidate pairs with their labels by
               order key, in batches that each hold one fine key range (a bucket has 2**FINE_BITS)
    shuffle    one bucket -> WORK/runs/bucket-B.arrow: its kept pairs, train then test, by order key

then datagen.pairs.outputs writes the pair shards and the parts of pairs.parquet from the runs.
WORK files: datagen.pairs.work. No unit holds label rows for all its pairs: a draw holds its
candidates in compact form and labels them a window at a time, a shuffle decides from the
compact columns and reads label rows one fine key range at a time.

`pair_views` pairs a views table in memory as one draw unit and one bucket: the same draws,
labels and cuts, so the same pairs in the same order as the stage over any number of units.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from datagen import DatagenError, storage
from datagen.pairs import cells
from datagen.pairs.candidates import Candidates, unit_candidates, view_ids
from datagen.pairs.cuts import STRATA_BITS, bucket_of, key_order, kept_in_order, plan_run, stratum_counts
from datagen.pairs.fractions import fill_fractions
from datagen.pairs.labels import COMPACT, LABEL_ROWS, NUMERIC_VIEW_COLUMNS, Labeller, class_counts, numeric_columns
from datagen.pairs.options import check_output_options, pair_params
from datagen.pairs.split import scene_keys, test_rule
from datagen.pairs.work import RUN_BATCH, Readers, Runs, one_chunk, open_batches, peak_rss, fresh_unit_memory, \
    unit_result, work_path, write_batches
from datagen.shards.layout import VIEW_CAMERA_COLUMNS, VIEW_COLUMNS
from datagen.shards.manifest import check_view_columns
from datagen.shards.pairs import INDEX_COLUMNS, counts_doc, empty_batch, table_columns

PART_COLUMNS = (*VIEW_COLUMNS, "scene_id", *(c for c in VIEW_CAMERA_COLUMNS if c not in VIEW_COLUMNS))
SCAN_COLUMNS = ("view_id", "pano_id", "scene_id", "heading_deg", "yaw_deg", "pitch_deg", "roll_deg", "world_yaw_deg",
                "east_m", "north_m", "up_m")
DRAW_COLUMNS = ("view_id", "pano_id", "scene_id", *NUMERIC_VIEW_COLUMNS, "shard", "offset", "size", "crc32",
                *(c for c in VIEW_CAMERA_COLUMNS if c not in NUMERIC_VIEW_COLUMNS), "_core")
FINE_BITS = 3  # a shuffle holds one of its bucket's 2**FINE_BITS key ranges of label rows at a time
HOLD_ROWS = 4096  # a shuffle holds up to max(this, a fine range's rows) test rows, else reads them again


def batch_of(table: pa.Table) -> pa.RecordBatch:
    return pa.RecordBatch.from_arrays([c.chunk(0) if c.num_chunks == 1 else c.combine_chunks()
                                       if c.num_chunks else pa.array([], c.type) for c in table.columns],
                                      schema=table.schema)


def split_batches(batch: pa.RecordBatch, cuts: np.ndarray) -> list[pa.RecordBatch]:
    """Consecutive slices; an empty one is made afresh (an empty slice is written with the whole
    buffers of its parent: 200 of them made a 30 MB part 400 MB)."""
    empty = empty_batch(batch.schema)
    return [batch.slice(int(a), int(b - a)) if b > a else empty for a, b in zip(cuts[:-1], cuts[1:])]


def views_file(path) -> pq.ParquetFile:
    try:
        return pq.ParquetFile(storage.open_read(path) if storage.is_url(path) else str(path))
    except (pa.ArrowException, OSError) as e:
        raise DatagenError(f"{path}: unreadable Parquet: {e}") from e


def read_group(path, group: int, wanted) -> pa.Table:
    pf = views_file(path)
    return pf.read_row_group(group, columns=[c for c in wanted if c in pf.schema_arrow.names])


def view_shards(batch) -> set:
    """The view shards the rows of a batch (index columns) point into."""
    return {s for j in "12" for s in pc.unique(batch.column(f"view{j}_shard")).to_pylist()}


def check_views(path, table: pa.Table) -> dict:
    """The scan's checks of a views table (headings, finite angles); its columns as numpy arrays."""
    cols = {n: (pc.fill_null(c, "") if pa.types.is_string(c.type) else c).to_numpy(zero_copy_only=False)
            for n, c in zip(table.column_names, table.columns)}
    check_view_columns(path, cols)
    return cols


# --- units ---

def scan(unit: tuple) -> dict:
    """(views path, row group, cell width): what the driver needs to plan, from a few columns."""
    path, group, width = unit
    table = read_group(path, group, SCAN_COLUMNS)
    cols = check_views(path, table)
    keys = cells.cell_keys(cols, width)
    uniq, counts = np.unique(keys, return_counts=True)
    pos = np.stack([np.asarray(cols[c], float) for c in ("east_m", "north_m", "up_m")], axis=1)
    bad = ~np.isfinite(pos).all(axis=1)
    return {"cells": uniq, "counts": counts, "scenes": scene_keys(table),
            "views": len(keys), "panos": int(len(np.unique(cols["pano_id"]))), "bad_views": int(bad.sum()),
            "bad_first": str(cols["pano_id"][np.flatnonzero(bad)[0]]) if bad.any() else None,
            "bad_panos": int(len(np.unique(cols["pano_id"][bad])))}


def partition(unit: tuple) -> int:
    """(views path, row group, first row, unit bounds, cell width, halo, out path): views by unit."""
    path, group, row0, bounds, width, halo, out = unit
    table = read_group(path, group, PART_COLUMNS)
    cols = {c: table.column(c).to_numpy(zero_copy_only=False) for c in ("pano_id", "east_m", "north_m")}
    rows, units, core = cells.destinations(cols, np.asarray(bounds, np.uint64), width, halo)
    table = table.take(pa.array(rows)).append_column("_row", pa.array(row0 + rows, pa.int64()))
    table = table.append_column("_core", pa.array(core))
    cuts = np.searchsorted(units, np.arange(len(bounds) + 1))
    batch = batch_of(table)
    write_batches(out, batch.schema, split_batches(batch, cuts))
    return len(rows)


def _unit_views(data_dir, u: int, n_parts: int) -> pa.Table:
    """Unit u's views (core and halo) from every partition file: the columns draw needs."""
    parts = []
    for i in range(n_parts):
        path = work_path(data_dir, "cells", i)
        names = open_batches(path).schema.names
        parts.append(open_batches(path, [n for n in DRAW_COLUMNS if n in names]).get_batch(u))
    return one_chunk(parts)


def sorted_candidates(table: pa.Table, core: np.ndarray, params, rule) -> tuple[Candidates, dict, object]:
    """A unit's candidates sorted by order key, its numeric view columns and its ids (draw's selection)."""
    views = numeric_columns(table)
    ids = view_ids(table)
    c = unit_candidates(views, ids, core, params, rule)
    return c.take(key_order(c.key)), views, ids


def draw(unit: tuple) -> dict:
    """(data dir, unit, partition files, PairParams, test rule, bucket bits, out path): its candidates.

    Selection holds every candidate in compact form, sorted by key; labels are then made and
    written a window at a time, each window cut at fine key-range bounds.
    """
    data_dir, u, n_parts, params, rule, bits, out = unit
    c0 = time.process_time()  # CPU time: what a core costs, on a busy machine too
    fresh_unit_memory()  # a worker runs every wave's units: this unit's peak is its own
    table = _unit_views(data_dir, u, n_parts)
    n_views = table.num_rows
    t0 = time.process_time()
    c, views, ids = sorted_candidates(table, table.column("_core").to_numpy(), params, rule)
    t1 = time.process_time()
    labeller = Labeller(table, views, ids, params.thresholds, params.angle_bins)
    del table  # what labels need of it, the labeller holds
    n, fine = len(c.key), 1 << (bits + FINE_BITS)
    starts = np.searchsorted(bucket_of(c.key, bits + FINE_BITS), np.arange(fine + 1))
    cuts = np.unique(np.r_[starts, np.arange(0, n, LABEL_ROWS)])  # batch k: rows cuts[k]..cuts[k + 1]
    seconds = {"read": t0 - c0, "select": t1 - t0, "labels": time.process_time() - t1}
    schema = labeller.batch(c, 0, 0).schema

    def batches():
        for w0 in range(0, n, LABEL_ROWS):
            t = time.process_time()
            w1 = min(n, w0 + LABEL_ROWS)
            batch = labeller.batch(c, w0, w1)
            seconds["labels"] += time.process_time() - t
            for k in range(int(np.searchsorted(cuts, w0)), int(np.searchsorted(cuts, w1))):
                yield batch.slice(int(cuts[k] - w0), int(cuts[k + 1] - cuts[k]))

    def result():  # for the driver; "seconds" for benchmarks only, never in an output
        seconds["write"] = time.process_time() - c0 - sum(seconds.values())
        return {"counts": stratum_counts(c.key, c.split, c.kind, c.cls, params.classes), "stats": c.stats,
                "test_scenes": c.test_scenes, "views": n_views, "candidates": n, "seconds": seconds}

    layout = np.searchsorted(cuts, starts).astype("<i8")  # first batch of each fine key range, then the end
    write_batches(out, schema.with_metadata({b"layout": layout.tobytes()}), batches(), result)
    return dict(unit_result(out), vm_hwm=peak_rss(), pid=os.getpid())  # after the write: its buffers count


def _fine_rows(readers: Readers, layouts: list, f: int, schema: pa.Schema) -> pa.Table:
    """Every unit's rows of fine key range f (unit order, each by key), one chunk a column."""
    parts = []
    for u, lay in enumerate(layouts):
        if lay[f + 1] > lay[f]:
            r = readers(u)
            parts += [r.get_batch(i) for i in range(lay[f], lay[f + 1])]
    return one_chunk(parts) if parts else schema.empty_table()


def _taken(table: pa.Table, pos: np.ndarray):
    """Rows pos of the table, RUN_BATCH at a time (one big take would be a second copy of them), their
    overlap fractions filled in (the angle rule's draw leaves them null: they cost only the kept pairs)."""
    for i in range(0, len(pos), RUN_BATCH):
        yield fill_fractions(table.take(pa.array(pos[i:i + RUN_BATCH])))


def shuffle(unit: tuple) -> dict:
    """(data dir, bucket, bucket bits, pairing units, keep (strata, 2, 2, 3), seed, out path): the
    bucket's kept pairs.

    The cuts are decided from the compact columns of every row; label rows are then read one fine
    key range at a time (the units' files are memory-mapped) and written in batches of RUN_BATCH.
    """
    data_dir, b, bits, n_units, keep, seed, out = unit
    fresh_unit_memory()
    fine = 1 << FINE_BITS
    cols: dict = {k: [] for k in COMPACT}
    layouts, seg_n, schema = [], np.zeros((n_units, fine), np.int64), None
    for u, path in enumerate(work_path(data_dir, "buckets", u) for u in range(n_units)):
        r = open_batches(path, COMPACT)
        lay = np.frombuffer(r.schema.metadata[b"layout"], "<i8")[b << FINE_BITS:((b + 1) << FINE_BITS) + 1]
        layouts.append(lay.tolist())
        for f in range(fine):
            for i in range(lay[f], lay[f + 1]):
                batch = r.get_batch(i)
                seg_n[u, f] += batch.num_rows
                for k in COMPACT:
                    cols[k].append(batch.column(k).to_numpy())
        if schema is None:
            schema = open_batches(path).schema.remove_metadata()
    cols = {k: np.concatenate(v) if v else np.zeros(0, np.uint64 if k == "_key" else np.int8) for k, v in cols.items()}
    idx = kept_in_order(cols["_key"], cols["_split"], cols["_kind"], cols["_cls"], np.asarray(keep),
                        b << (STRATA_BITS - bits), seed)  # train then test, each by key
    rows = len(cols["_key"])
    split = cols["_split"][idx]
    del cols
    # where each kept row lies: its fine range, and its row in that range's table (_fine_rows)
    seg = np.searchsorted(np.cumsum(seg_n.ravel()), idx, side="right")
    f_of = (seg % fine).astype(np.int16)
    pos = (idx - (np.cumsum(seg_n.ravel()) - seg_n.ravel())[seg] + (np.cumsum(seg_n, axis=0) - seg_n).ravel()[seg])
    pos = pos.astype(np.int32)
    del idx, seg
    n_test = int(np.sum(split == 1))
    n_train = len(split) - n_test
    hold = n_test <= max(HOLD_ROWS, rows >> FINE_BITS)  # test rows few: kept from the one pass
    shards: set = set()
    readers = Readers(data_dir, n_units)

    def pieces():
        held = []
        for f in range(fine):
            tr = slice(*np.searchsorted(f_of[:n_train], [f, f + 1]))
            te = slice(*(n_train + np.searchsorted(f_of[n_train:], [f, f + 1])))
            if tr.stop == tr.start and (te.stop == te.start or not hold):
                continue
            t = _fine_rows(readers, layouts, f, schema)
            yield from _taken(t, pos[tr])
            if hold and te.stop > te.start:
                held += list(_taken(t, pos[te]))
            del t  # before the next range is read
        yield from held
        for f in ([] if hold else range(fine)):
            te = slice(*(n_train + np.searchsorted(f_of[n_train:], [f, f + 1])))
            if te.stop > te.start:
                yield from _taken(_fine_rows(readers, layouts, f, schema), pos[te])

    def batches():
        runs = Runs()
        for piece in pieces():
            for batch in runs.add(piece):
                shards.update(view_shards(batch))
                yield batch
        for batch in runs.flush():
            shards.update(view_shards(batch))
            yield batch

    def result():
        return {"train": n_train, "test": n_test, "view_shards": sorted(shards), "rows": rows}

    write_batches(out, schema, batches(), result)
    return dict(result(), vm_hwm=peak_rss(), pid=os.getpid())


# --- in memory: one unit, one bucket ---

@dataclass
class PairTable:
    table: pa.Table  # pairs.parquet's rows and columns as the index store writes them (TABLE + INDEX_COLUMNS)
    counts: dict = field(default_factory=dict)   # split -> kind -> overlap class -> n
    test_scenes: list = field(default_factory=list)
    notes: list = field(default_factory=list)


def pair_views(views: pa.Table, *, max_translation=None, min_translation=None, pairs_per_pano=None,
               cross_pairs_per_pano=None, overlap_mix="natural", overlap_by="angle", overlap_thresholds=None,
               test_pairs=1000, test_scenes=None, shard_size=1000, seed=0, run: str = "") -> PairTable:
    """The pairs of a views table (views.parquet's columns), in this process: the stage run as one
    draw unit that holds every view and one shuffle bucket, so the rows are those pair_dataset
    writes (store="index", the pair run's token `run`), in its order. Memory grows with the pairs
    (~400 bytes each): for tests and benchmarks; `datagen pair` runs out of core."""
    params = pair_params(max_translation=max_translation, min_translation=min_translation,
                         pairs_per_pano=pairs_per_pano, cross_pairs_per_pano=cross_pairs_per_pano,
                         overlap_mix=overlap_mix, overlap_by=overlap_by, overlap_thresholds=overlap_thresholds,
                         test_pairs=test_pairs, seed=seed)
    check_output_options(shard_size, "index")
    missing = [c for c in VIEW_COLUMNS if c not in views.column_names]
    if missing:
        raise DatagenError(f"views: missing column(s) {', '.join(missing)}")
    check_views("views", views.select([c for c in SCAN_COLUMNS if c in views.column_names]))
    notes: list[str] = []
    rule = test_rule(scene_keys(views), test_scenes, params, notes)
    c, cols, ids = sorted_candidates(views, np.ones(views.num_rows, bool), params, rule)
    labeller = Labeller(views, cols, ids, params.thresholds, params.angle_bins)
    schema = labeller.batch(c, 0, 0).schema
    rows = pa.Table.from_batches([labeller.batch(c, w, min(len(c.key), w + LABEL_ROWS))
                                  for w in range(0, len(c.key), LABEL_ROWS)], schema=schema)
    keep = plan_run(stratum_counts(c.key, c.split, c.kind, c.cls, params.classes), c.stats, params, rule, notes)
    idx = kept_in_order(c.key, c.split, c.kind, c.cls, keep, 0, params.seed)
    rows = fill_fractions(rows.take(pa.array(idx)))
    n_train = int(np.sum(c.split[idx] == 0))
    parts = []
    for split, t in (("train", rows.slice(0, n_train)), ("test", rows.slice(n_train))):
        out = table_columns(t, split, 0, int(shard_size), run)
        for name in INDEX_COLUMNS:
            out = out.append_column(name, t.column(name))
        parts.append(out)
    counts = class_counts(rows)
    return PairTable(pa.concat_tables(parts).combine_chunks(), counts_doc(counts), c.test_scenes, notes)
