"""The pair stage's work units; each a pure function of its arguments and input files.

    scan       one row group of views.parquet -> cell counts, scene keys, view shards (no file)
    partition  one row group -> WORK/cells/part-R.arrow, one record batch per pairing unit
               (its core views and the halo views it needs)
    draw       one pairing unit -> WORK/buckets/unit-U.arrow: candidate pairs with their labels by
               order key, in batches that each hold one fine key range (a bucket has 2**FINE_BITS)
    shuffle    one bucket -> WORK/runs/bucket-B.arrow: its kept pairs, train then test, by order key
    shard      one pair shard -> pairs/{split}-NNNNNN.tar, read from the runs, JPEGs copied by offset

WORK files: datagen.pairs.work. No unit holds label rows for all its pairs: a draw holds its
candidates in compact form and labels them a window at a time, a shuffle decides from the
compact columns and reads label rows one fine key range at a time.
"""
from __future__ import annotations

import os
import time

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from datagen import DatagenError, storage
from datagen.pairs import cells
from datagen.pairs.cuts import STRATA_BITS, apply_cuts, bucket_of
from datagen.pairs.ids import from_arrow
from datagen.pairs.keys import key_order, string_keys
from datagen.pairs.labels import scene_ids
from datagen.pairs.rows import LABEL_ROWS, NUMERIC_VIEW_COLUMNS, Labeller, take_str
from datagen.pairs.select import cell_counts, unit_candidates
from datagen.pairs.table import TABLE_COLUMNS, write_pair_shard
from datagen.pairs.work import (COMPACT, RUN_BATCH, WORK_DIR, Readers, Runs, one_chunk, open_batches,  # noqa: F401
                                peak_rss, unit_result, work_path, write_batches)
from datagen.shards.layout import VIEW_COLUMNS
from datagen.shards.manifest import check_view_columns

PART_COLUMNS = (*VIEW_COLUMNS, "scene_id")
DRAW_COLUMNS = ("view_id", "pano_id", "scene_id", *NUMERIC_VIEW_COLUMNS, "shard", "offset", "size", "_core")
FINE_BITS = 3  # a shuffle holds one of its bucket's 2**FINE_BITS key ranges of label rows at a time
HOLD_ROWS = 4096  # a shuffle holds up to max(this, a fine range's rows) test rows, else reads them again


def batch_of(table: pa.Table) -> pa.RecordBatch:
    return pa.RecordBatch.from_arrays([c.chunk(0) if c.num_chunks == 1 else c.combine_chunks()
                                       if c.num_chunks else pa.array([], c.type) for c in table.columns],
                                      schema=table.schema)


def split_batches(batch: pa.RecordBatch, cuts: np.ndarray) -> list[pa.RecordBatch]:
    """Consecutive slices; an empty one is made afresh (an empty slice is written with the whole
    buffers of its parent: 200 of them made a 30 MB part 400 MB)."""
    empty = pa.RecordBatch.from_arrays([pa.array([], f.type) for f in batch.schema], schema=batch.schema)
    return [batch.slice(int(a), int(b - a)) if b > a else empty for a, b in zip(cuts[:-1], cuts[1:])]


def numpy_columns(table: pa.Table) -> dict[str, np.ndarray]:
    out = {}
    for name in table.column_names:
        col = table.column(name)
        if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            out[name] = pc.fill_null(col, "").to_numpy(zero_copy_only=False).astype(str)
        elif pa.types.is_list(col.type):
            flat = pc.list_flatten(col).to_numpy()
            out[name] = flat.reshape(len(col), -1) if len(col) else np.zeros((0, 9 if name == "rotation" else 3))
        else:
            out[name] = col.to_numpy(zero_copy_only=False)
    return out


def views_file(path) -> pq.ParquetFile:
    try:
        return pq.ParquetFile(storage.open_read(path) if storage.is_url(path) else str(path))
    except (pa.ArrowException, OSError) as e:
        raise DatagenError(f"{path}: unreadable Parquet: {e}") from e


def read_group(path, group: int, wanted) -> pa.Table:
    pf = views_file(path)
    return pf.read_row_group(group, columns=[c for c in wanted if c in pf.schema_arrow.names])


# --- units ---

def scan(unit: tuple) -> dict:
    """(views path, row group, cell width): what the driver needs to plan, from a few columns."""
    path, group, width = unit
    cols = numpy_columns(read_group(path, group, ("view_id", "pano_id", "scene_id", "heading_deg", "yaw_deg",
                                                   "pitch_deg", "roll_deg", "world_yaw_deg", "east_m",
                                                   "north_m", "up_m")))
    check_view_columns(path, cols)
    keys = cells.cell_keys(cols, width)
    uniq, counts = np.unique(keys, return_counts=True)
    pos = np.stack([np.asarray(cols[c], float) for c in ("east_m", "north_m", "up_m")], axis=1)
    bad = ~np.isfinite(pos).all(axis=1)
    return {"cells": uniq, "counts": counts, "scenes": np.unique(string_keys(np.unique(scene_ids(cols)))),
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


def draw(unit: tuple) -> dict:
    """(data dir, unit, partition files, PairParams, test rule, bucket bits, out path): its candidates.

    Selection holds every candidate in compact form, sorted by key; labels are then made and
    written a window at a time, each window cut at fine key-range bounds.
    """
    data_dir, u, n_parts, params, rule, bits, out = unit
    c0 = time.process_time()  # CPU time: what a core costs, on a busy machine too
    table = _unit_views(data_dir, u, n_parts)
    n_views = table.num_rows
    views = {n: table.column(n).to_numpy() for n in NUMERIC_VIEW_COLUMNS}
    t0 = time.process_time()
    ids = from_arrow(table)
    c = unit_candidates(views, table.column("_core").to_numpy(), params, rule, ids, classify=False)
    c = c.take(key_order(c.key))
    c.cls = np.zeros(len(c.key), np.int8)
    t1 = time.process_time()
    labeller = Labeller(table, views, ids)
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
        return {"counts": cell_counts(c).tolist(), "stats": c.stats, "test_scenes": c.test_scenes,
                "views": n_views, "candidates": n, "seconds": seconds}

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
    """Rows pos of the table, RUN_BATCH at a time (one big take would be a second copy of them)."""
    for i in range(0, len(pos), RUN_BATCH):
        yield table.take(pa.array(pos[i:i + RUN_BATCH]))


def shuffle(unit: tuple) -> dict:
    """(data dir, bucket, bucket bits, pairing units, keep (strata, 2, 2, 3), seed, out path): the
    bucket's kept pairs.

    The cuts are decided from the compact columns of every row; label rows are then read one fine
    key range at a time (the units' files are memory-mapped) and written in batches of RUN_BATCH.
    """
    data_dir, b, bits, n_units, keep, seed, out = unit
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
    idx = apply_cuts(cols["_key"], cols["_split"], cols["_kind"], cols["_cls"], np.asarray(keep),
                     b << (STRATA_BITS - bits), seed)
    rows = len(cols["_key"])
    split = cols["_split"][idx]
    del cols
    order = np.argsort(split, kind="stable")  # train then test, each by key
    idx, split = idx[order], split[order]
    # where each kept row lies: its fine range, and its row in that range's table (_fine_rows)
    seg = np.searchsorted(np.cumsum(seg_n.ravel()), idx, side="right")
    f_of = (seg % fine).astype(np.int16)
    pos = (idx - (np.cumsum(seg_n.ravel()) - seg_n.ravel())[seg] + (np.cumsum(seg_n, axis=0) - seg_n).ravel()[seg])
    pos = pos.astype(np.int32)
    del idx, seg, order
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
                shards.update(pc.unique(batch.column("_src1")).to_pylist())
                shards.update(pc.unique(batch.column("_src2")).to_pylist())
                yield batch
        for batch in runs.flush():
            shards.update(pc.unique(batch.column("_src1")).to_pylist())
            shards.update(pc.unique(batch.column("_src2")).to_pylist())
            yield batch

    def result():
        return {"train": n_train, "test": n_test, "view_shards": sorted(shards), "rows": rows}

    write_batches(out, schema, batches(), result)
    return dict(result(), vm_hwm=peak_rss(), pid=os.getpid())


def read_rows(slices) -> pa.Table:
    """Rows [lo, hi) of run files, concatenated: [(path, lo, hi), ...]."""
    parts = []
    for path, lo, hi in slices:
        r = open_batches(path)
        for i in range(lo // RUN_BATCH, -(-hi // RUN_BATCH)):
            b = r.get_batch(i)
            a0 = max(lo - i * RUN_BATCH, 0)
            parts.append(b.slice(a0, min(hi - i * RUN_BATCH, b.num_rows) - a0))
    return pa.Table.from_batches(parts) if parts else None


def final_columns(table: pa.Table, split: str, pos0: int, shard_size: int, pairs_dir: str) -> pa.Table:
    """The pairs.parquet columns of rows of one split starting at position pos0."""
    from datagen.shards.tar import shard_name
    k = np.arange(pos0, pos0 + table.num_rows)
    pid = pa.array([f"{split}-{i:08d}" for i in k.tolist()], pa.string())
    names = np.array([f"{pairs_dir}/{shard_name(split, i)}" for i in range(k[0] // shard_size,
                                                                            k[-1] // shard_size + 1)]) \
        if len(k) else np.zeros(0, str)
    shard = take_str(names, k // shard_size - (k[0] // shard_size if len(k) else 0))
    cols = {"pair_id": pid, "shard": shard, "index": pa.array(k % shard_size, pa.int64())}
    return pa.table({n: cols[n] if n in cols else table.column(n) for n in TABLE_COLUMNS})


def write_shard_unit(unit: tuple) -> dict:
    """(data dir, shard relpath, split, first position, shard size, pairs dir, run slices): one pair shard."""
    data_dir, rel, split, pos0, shard_size, pairs_dir, slices = unit
    table = read_rows(slices)
    cols = numpy_columns(final_columns(table, split, pos0, shard_size, pairs_dir))
    for j in "12":
        cols[f"_src{j}"] = table.column(f"_src{j}").to_numpy(zero_copy_only=False).astype(str)
        cols[f"_off{j}"] = table.column(f"_off{j}").to_numpy()
        cols[f"_size{j}"] = table.column(f"_size{j}").to_numpy()
    return write_pair_shard((data_dir, rel, cols))
