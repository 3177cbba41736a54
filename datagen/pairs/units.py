"""The pair stage's work units; each a pure function of its arguments and input files.

    scan       one row group of views.parquet -> cell counts, scene keys, view shards (no file)
    partition  one row group -> WORK/cells/part-R.arrow, one record batch per pairing unit
               (its core views and the halo views it needs)
    draw       one pairing unit -> WORK/buckets/unit-U.arrow: candidate pairs with their labels,
               one record batch per bucket (a range of order keys); the unit's counts in its metadata
    shuffle    one bucket -> WORK/runs/bucket-B.arrow: its kept pairs, train then test, by order key
    shard      one pair shard -> pairs/{split}-NNNNNN.tar, read from the runs, JPEGs copied by offset

WORK files are Arrow IPC (lz4), written atomically under their final names, so a file that
exists is complete and a resumed run skips its unit.
"""
from __future__ import annotations

import json
import time

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from datagen import DatagenError, storage
from datagen.pairs import cells
from datagen.pairs.cuts import apply_cuts, bucket_of
from datagen.pairs.keys import string_keys
from datagen.pairs.labels import LABEL_COLUMNS, numeric_labels, scene_ids
from datagen.pairs.select import cell_counts, unit_candidates
from datagen.pairs.table import TABLE_COLUMNS, write_pair_shard
from datagen.shards.layout import SPLITS, VIEW_COLUMNS
from datagen.shards.manifest import check_view_columns
from datagen import geometry as geo

WORK_DIR = "pairs.work"
RUN_BATCH = 4096
PART_COLUMNS = (*VIEW_COLUMNS, "scene_id")
INTERNAL = ("_key", "_split", "_kind", "_cls", "_src1", "_off1", "_size1", "_src2", "_off2", "_size2")


def work_path(data_dir, kind: str, i: int) -> str:
    name = {"cells": "part", "buckets": "unit", "runs": "bucket"}[kind]
    return storage.join(data_dir, WORK_DIR, kind, f"{name}-{i:06d}.arrow")


# --- files ---

def write_batches(path, schema: pa.Schema, batches, result: dict | None = None) -> None:
    meta = {b"result": json.dumps(result).encode()} if result is not None else None
    with storage.atomic_write(path) as f:
        with pa.ipc.new_file(f, schema.with_metadata(meta),
                             options=pa.ipc.IpcWriteOptions(compression="lz4")) as w:
            for b in batches:
                w.write_batch(b)


def open_batches(path) -> pa.ipc.RecordBatchFileReader:
    try:
        src = pa.BufferReader(storage.read_bytes(path)) if storage.is_url(path) else pa.memory_map(str(path))
        return pa.ipc.open_file(src)
    except (pa.ArrowException, OSError) as e:
        raise DatagenError(f"{path}: unreadable work file ({e}); remove {WORK_DIR}/ and rerun") from e


def unit_result(path) -> dict:
    return json.loads(open_batches(path).schema.metadata[b"result"])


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


def peak_rss() -> int:
    """This process's peak RSS in bytes (VmHWM; 0 where /proc is missing): for benchmarks only."""
    try:
        with open("/proc/self/status") as f:
            return next((int(ln.split()[1]) * 1024 for ln in f if ln.startswith("VmHWM:")), 0)
    except OSError:
        return 0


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


def _take_str(values: np.ndarray, rows: np.ndarray) -> pa.Array:
    return pa.array(values, pa.string()).take(pa.array(rows))


def _list_column(v: np.ndarray) -> pa.Array:
    flat = np.ascontiguousarray(v, dtype=np.float64)
    offsets = np.arange(0, flat.size + 1, max(1, flat.shape[1]), dtype=np.int32)[:len(flat) + 1]
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat.reshape(-1)))


def label_table(table: pa.Table, views: dict, c) -> pa.RecordBatch:
    """The pairs' label columns (pairs.parquet types, no pair_id/shard/index) and the internal ones."""
    num = numeric_labels(views, c.view1, c.view2)
    scenes = pa.array(scene_ids({"pano_id": table.column("pano_id").to_numpy(zero_copy_only=False),
                                 **({"scene_id": table.column("scene_id").to_numpy(zero_copy_only=False)}
                                    if "scene_id" in table.column_names else {})}), pa.string())
    v1, v2 = pa.array(c.view1), pa.array(c.view2)
    col = {n: table.column(n).combine_chunks() for n in ("view_id", "pano_id", "shard")}
    strings = {"view1": (col["view_id"], v1), "view2": (col["view_id"], v2), "pano1": (col["pano_id"], v1),
               "pano2": (col["pano_id"], v2), "scene1": (scenes, v1), "scene2": (scenes, v2)}
    out = {}
    for name in LABEL_COLUMNS:
        if name == "pair_id":
            continue
        if name in strings:
            src, rows = strings[name]
            out[name] = src.take(rows)
        elif name == "split":
            out[name] = _take_str(np.array(SPLITS), c.split.astype(np.int64))
        elif name == "overlap":
            out[name] = _take_str(np.array(geo.OVERLAP_CLASSES), c.cls.astype(np.int64))
        elif name in ("rotation", "translation"):
            out[name] = _list_column(num[name])
        elif num[name].dtype.kind in "iu":
            out[name] = pa.array(num[name].astype(np.int64))
        else:
            out[name] = pa.array(num[name].astype(np.float64))
    out["_key"] = pa.array(c.key, pa.uint64())
    out["_split"], out["_kind"], out["_cls"] = (pa.array(x.astype(np.int8)) for x in (c.split, c.kind, c.cls))
    off, size = (table.column(n).to_numpy().astype(np.int64) for n in ("offset", "size"))
    for j, rows in (("1", c.view1), ("2", c.view2)):
        out[f"_src{j}"] = col["shard"].take(pa.array(rows))
        out[f"_off{j}"] = pa.array(off[rows])
        out[f"_size{j}"] = pa.array(size[rows])
    return pa.RecordBatch.from_pydict(out)


def draw(unit: tuple) -> dict:
    """(data dir, unit, partition files, PairParams, test rule, bucket bits, out path): its candidates."""
    data_dir, u, n_parts, params, rule, bits, out = unit
    parts = [open_batches(work_path(data_dir, "cells", i)).get_batch(u) for i in range(n_parts)]
    table = pa.Table.from_batches(parts)
    views = numpy_columns(table.drop_columns([n for n in ("shard", "offset", "size") if n in table.column_names]))
    t0 = time.process_time()  # CPU time: what a core costs, on a busy machine too
    c = unit_candidates(views, views["_core"].astype(bool), params, rule)
    c = c.take(np.argsort(c.key, kind="stable"))
    t1 = time.process_time()
    batch = label_table(table, views, c)
    t2 = time.process_time()
    cuts = np.searchsorted(bucket_of(c.key, bits), np.arange((1 << bits) + 1))
    result = {"counts": cell_counts(c, bits).tolist(), "stats": c.stats, "test_scenes": c.test_scenes,
              "views": int(table.num_rows), "candidates": int(len(c.key)),
              "seconds": {"select": t1 - t0, "labels": t2 - t1}}  # for benchmarks; never in an output
    write_batches(out, batch.schema, split_batches(batch, cuts), result)
    return dict(result, vm_hwm=peak_rss())  # after the write: its buffers count


def shuffle(unit: tuple) -> dict:
    """(data dir, bucket, pairing units, keep (2, 2, 3), test cap, out path): the bucket's kept pairs."""
    data_dir, b, n_units, keep, cap, out = unit
    table = pa.Table.from_batches([open_batches(work_path(data_dir, "buckets", i)).get_batch(b)
                                   for i in range(n_units)])
    cols = {k: table.column(k).to_numpy() for k in ("_key", "_split", "_kind", "_cls")}
    idx = apply_cuts(cols["_key"], cols["_split"], cols["_kind"], cols["_cls"], np.asarray(keep), int(cap))
    idx = idx[np.argsort(cols["_split"][idx], kind="stable")]  # train then test, each by key
    kept = table.take(pa.array(idx)).combine_chunks()
    split = cols["_split"][idx]
    shards = sorted(set(pc.unique(kept.column("_src1")).to_pylist()) | set(pc.unique(kept.column("_src2")).to_pylist()))
    result = {"train": int(np.sum(split == 0)), "test": int(np.sum(split == 1)), "view_shards": shards,
              "rows": int(len(cols["_key"]))}
    write_batches(out, kept.schema, kept.to_batches(max_chunksize=RUN_BATCH), result)
    return dict(result, vm_hwm=peak_rss())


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
    shard = _take_str(names, k // shard_size - (k[0] // shard_size if len(k) else 0))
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
