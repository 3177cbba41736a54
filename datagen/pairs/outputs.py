"""The units that write what a pair run leaves, from the shuffle's runs: pair shards and the parts
of pairs.parquet.

    shard   one pair shard -> pairs/{split}-NNNNNN.tar: its rows of the runs, JPEGs copied by offset
    part    one part -> pairs.parquet/part-NNNNN.parquet: its rows of the runs, a row group at a time

The runs hold each bucket's kept rows, train then test, by order key; a split's position p is the
p-th of its rows over the buckets in order (`RunSpans`). Both kinds of unit read only their rows
(`read_rows`), so they run in parallel and the driver never streams pairs.parquet; what they write
depends on the plan (datagen.shards.pairs: shard_plan, part_plan), never on the units or workers.
"""
from __future__ import annotations

import numpy as np
import pyarrow as pa

from datagen import DatagenError, storage
from datagen.pairs.labels import class_counts
from datagen.pairs.work import RUN_BATCH, open_batches, work_path
from datagen.shards.index import crc_problem, sample_jsons
from datagen.shards.layout import SPLITS
from datagen.shards.pairs import (GROUP_ROWS, INDEX_COLUMNS, INDEX_SCHEMA, TABLE_SCHEMA, Planned, table_columns,
                                  write_part)
from datagen.shards.tar import write_shard


class RunSpans:
    """Where each split's positions lie in the runs: bucket b's rows of a split follow those of the
    buckets before it (`runs_n`: each bucket's train and test rows)."""

    def __init__(self, data_dir, runs_n: list[dict]):
        self.spans: dict[str, list] = {}
        for s, split in enumerate(SPLITS):
            spans, pos = [], 0  # (run path, row offset of this split in the run, first position, n)
            for b, n in enumerate(runs_n):
                spans.append((work_path(data_dir, "runs", b), 0 if s == 0 else n["train"], pos, n[split]))
                pos += n[split]
            self.spans[split] = spans

    def slices(self, split: str, lo: int, hi: int) -> list[tuple[str, int, int]]:
        """[(run path, first row, end row)] of positions lo..hi-1 of `split`."""
        return [(p, off + max(lo, p0) - p0, off + min(hi, p0 + m) - p0)
                for p, off, p0, m in self.spans[split] if m and p0 < hi and p0 + m > lo]

    def groups(self, part: Planned) -> list[tuple[str, int, list]]:
        """A part's row groups: (split, first position, slices) of GROUP_ROWS rows each (the last fewer)."""
        end = part.pos0 + part.count
        return [(part.split, g, self.slices(part.split, g, min(g + GROUP_ROWS, end)))
                for g in range(part.pos0, end, GROUP_ROWS)]


def read_rows(slices) -> pa.Table | None:
    """Rows [lo, hi) of run files, concatenated: [(path, lo, hi), ...]."""
    parts = []
    for path, lo, hi in slices:
        r = open_batches(path)
        for i in range(lo // RUN_BATCH, -(-hi // RUN_BATCH)):
            b = r.get_batch(i)
            a0 = max(lo - i * RUN_BATCH, 0)
            parts.append(b.slice(a0, min(hi - i * RUN_BATCH, b.num_rows) - a0))
    return pa.Table.from_batches(parts) if parts else None


def final_rows(rows: pa.Table, split: str, pos0: int, shard_size: int, run: str, index: bool) -> pa.Table:
    """pairs.parquet's rows of run rows of one split from position pos0 (`index`: with INDEX_COLUMNS)."""
    t = table_columns(rows, split, pos0, shard_size, run)
    for name in (INDEX_COLUMNS if index else ()):
        t = t.append_column(name, rows.column(name))
    return t


def write_pair_shard(data_dir, rel: str, table: pa.Table) -> dict:
    """One pair shard from its rows (TABLE_COLUMNS and INDEX_COLUMNS): each view's JPEG read by offset
    and checked against its crc32, the JSON built here, in the worker; {path, count, size, sha256}."""
    ref = {j: [table.column(f"view{j}_{c}").to_pylist() for c in ("shard", "offset", "size", "crc32")] for j in "12"}
    wanted: dict[str, list[tuple[int, int]]] = {}
    for j in "12":
        for src, off, size in zip(*ref[j][:3]):
            wanted.setdefault(src, []).append((off, size))
    got = {src: storage.read_ranges(storage.join(data_dir, src), r) for src, r in sorted(wanted.items())}
    views = {j: table.column(f"view{j}").to_pylist() for j in "12"}
    out = []
    for k, (pair_id, js) in enumerate(zip(table.column("pair_id").to_pylist(), sample_jsons(table))):
        img = [got[ref[j][0][k]][(ref[j][1][k], ref[j][2][k])] for j in "12"]
        for j, data in zip("12", img):  # the driver hashed the view shards; this names the very view
            problem = crc_problem(data, ref[j][3][k])
            if problem:
                raise DatagenError(f"{storage.join(data_dir, ref[j][0][k])}: view {views[j][k]} at offset "
                                   f"{ref[j][1][k]}: {problem}; rerun datagen render")
        out.append((pair_id, {"img1.jpg": img[0], "img2.jpg": img[1], "json": js}))
    info = write_shard(storage.join(data_dir, rel), out)
    return {"path": rel, "count": info.count, "size": info.size, "sha256": info.sha256}


def write_shard_unit(unit: tuple) -> dict:
    """(data dir, shard relpath, split, first position, shard size, run token, run slices): one pair shard."""
    data_dir, rel, split, pos0, shard_size, run, slices = unit
    return write_pair_shard(data_dir, rel, final_rows(read_rows(slices), split, pos0, shard_size, run, True))


def write_part_unit(unit: tuple) -> dict:
    """(data dir, part relpath, its row groups [(split, first position, run slices)], shard size, run
    token, store): one part of pairs.parquet; {path, rows, size, sha256, counts (split, kind, class)}."""
    data_dir, rel, groups, shard_size, run, store = unit
    index = store == "index"
    schema = pa.schema([*TABLE_SCHEMA, *(INDEX_SCHEMA if index else ())])
    counts = np.zeros((2, 2, 3), np.int64)

    def tables():
        nonlocal counts
        for split, pos0, slices in groups:
            rows = read_rows(slices)
            counts += class_counts(rows)
            yield final_rows(rows, split, pos0, shard_size, run, index)

    rec = write_part(storage.join(data_dir, rel), schema, tables())
    return {"path": rel, **rec, "counts": counts.tolist()}
