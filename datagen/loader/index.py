"""The read stage for an index-store folder: the samples of a worker's pieces, built from the rows
of pairs.parquet and the view JPEGs they point at (datagen.shards.index), instead of read from
pair tars. Same contract as stages.read_samples: exactly sum(stop - start) items, in plan order.

A worker reads only the row groups its pieces cover (a small LRU of them), CHUNK rows at a time,
and checks that every row is the one the shard plan puts there. A view that is not a whole JPEG,
or lies outside its shard, is bad data: its sample goes on to the decode stage, which skips,
counts and names it (decode.SampleError). A view shard that cannot be read is counted like a
corrupt shard, its samples replaced by repeats.
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Iterable, Iterator, Sequence

import pyarrow as pa

from datagen import DatagenError
from datagen.loader.sources import READ_ERRORS, DatasetChanged, IndexSource, PairRun, check_run
from datagen.loader.stages import BadSample, Counters
from datagen.shards.index import ViewReader, pair_samples
from datagen.shards.pairs import open_part

CHUNK = 64  # rows converted and read at a time: one batch of ranged reads remotely


class ChangedManifest(DatasetChanged):
    """pairs.parquet is not the file the plan was made from: stop, never read other rows."""


class PairRows:
    """Rows of pairs.parquet by position, read a row group of a part at a time (the last `cache` kept)."""

    def __init__(self, src: IndexSource, columns: Sequence[str], cache: int = 2):
        self.src, self.columns, self.cache = src, list(columns), cache
        self.files, self.groups = {}, OrderedDict()

    def _open(self, i: int):
        """Part i, opened once; refused when its rows or row groups are not those the plan was made from."""
        pf = self.files.get(i)
        if pf is None:
            url, rows = self.src.parts[i]
            pf = self.files[i] = open_part(url, ranged=True)
            meta = pf.metadata
            row, starts = sum(r for _, r in self.src.parts[:i]), []
            for g in range(meta.num_row_groups):
                starts.append(row)
                row += meta.row_group(g).num_rows
            want = [r0 for r0, (p, _) in zip(self.src.row_groups, self.src.groups) if p == i]
            if meta.num_rows != rows or starts != want:
                raise ChangedManifest(f"{self.src.pairs}: changed since the loader was built ({url}: "
                                      f"{meta.num_rows} rows, {rows} then)")
        return pf

    def _group(self, g: int):
        t = self.groups.get(g)
        if t is None:
            part, k = self.src.groups[g]
            t = self.groups[g] = self._open(part).read_row_group(k, columns=self.columns, use_threads=False)
            while len(self.groups) > self.cache:
                self.groups.popitem(last=False)
        else:
            self.groups.move_to_end(g)
        return t

    def take(self, lo: int, n: int) -> dict[str, list]:
        """Rows lo..lo+n-1 as {column: list}."""
        import bisect

        if lo < 0 or n < 1 or lo + n > self.src.rows:
            raise ChangedManifest(f"{self.src.pairs}: rows {lo}..{lo + n - 1} asked for, it has {self.src.rows}")
        starts, parts, row = self.src.row_groups, [], lo
        while row < lo + n:
            g = bisect.bisect_right(starts, row) - 1
            t = self._group(g)
            a = row - starts[g]
            take = min(t.num_rows - a, lo + n - row)
            parts.append(t.slice(a, take))
            row += take
        t = parts[0] if len(parts) == 1 else pa.concat_tables(parts)
        return {c: t.column(c).to_pylist() for c in self.columns}


def _check_rows(src: IndexSource, cols: dict, rel: str, start: int, row: int) -> None:
    n = len(cols["index"])
    if cols["index"] != list(range(start, start + n)) or set(cols["shard"]) != {rel} or set(cols["split"]) != {src.split}:
        i = next(i for i in range(n) if (cols["split"][i], cols["shard"][i], cols["index"][i]) != (src.split, rel, start + i))
        raise ChangedManifest(f"{src.pairs}: row {row + i} is {cols['split'][i]} {cols['shard'][i]} #{cols['index'][i]}, "
                           f"the shard plan says {src.split} {rel} #{start + i}; the file changed since the "
                           "loader was built")


def read_index_samples(pieces: Iterable[tuple[str, int, int]], counters: Counters, src: IndexSource,
                       fallback: Sequence[str] = (), run: PairRun | None = None) -> Iterator[tuple[str, str, dict]]:
    """(where, key, {ext: bytes}) for samples start..stop-1 of each (virtual shard url, start, stop)
    piece, as read_samples gives them from tars; `where` names the row and the view shards. A file
    that cannot be read while dataset.json says the folder was re-paired is DatasetChanged."""
    rows = PairRows(src, src.columns)
    reader = ViewReader(src.folder, src.view_sizes)
    try:
        last, pending = None, 0
        for url, start, stop in pieces:
            rel, row0, _ = src.shards[url]
            lost: dict[str, list] = {}  # unreadable file -> [samples, why]
            for a in range(start, stop, CHUNK):
                b = min(a + CHUNK, stop)
                try:
                    cols = rows.take(row0 + a, b - a)
                except ChangedManifest:
                    raise
                except (*READ_ERRORS, pa.ArrowException) as e:  # pairs.parquet unreadable here: like a corrupt shard
                    check_run(run)
                    samples = [None] * (b - a)
                    lost.setdefault(src.pairs, [0, f"{type(e).__name__}: {e}"])[0] += b - a
                else:
                    _check_rows(src, cols, rel, a, row0 + a)
                    samples = pair_samples(cols, reader)
                if any(s is not None and s.lost for s in samples):
                    check_run(run)  # a view shard gone because the folder is being re-rendered: stop
                for i, s in enumerate(samples):
                    if s is None or s.lost:
                        if s is not None:
                            lost.setdefault(s.lost[0], [0, s.lost[1]])[0] += 1
                        counters.add("skipped_samples")
                        if last is None:
                            pending += 1
                        else:
                            counters.add("padded_samples")
                            yield last
                        continue
                    item = (f"{src.pairs} row {row0 + a + i} ({s.where})", s.key,
                            BadSample(s.bad) if s.bad else s.parts)
                    yield item
                    if s.bad:
                        continue
                    last = item
                    for _ in range(pending):
                        counters.add("padded_samples")
                        yield last
                    pending = 0
            for f, (n, why) in lost.items():
                counters.events.append((f, f"{f}: unreadable ({why}): {n} sample(s) of {url} {start}..{stop - 1} "
                                           "skipped, replaced by repeats"))
        if pending:
            last = _first_sample(rows, reader, src, fallback, run)
            for _ in range(pending):
                counters.add("padded_samples")
                yield last
    finally:
        reader.close()


def _first_sample(rows: PairRows, reader: ViewReader, src: IndexSource, urls: Sequence[str], run: PairRun | None):
    """Nothing readable in a worker's range: borrow the first good sample of any shard (none anywhere
    while the folder is re-paired: DatasetChanged)."""
    for url in urls:
        rel, row0, count = src.shards[url]
        try:
            cols = rows.take(row0, min(CHUNK, count))
        except ChangedManifest:
            raise
        except (*READ_ERRORS, pa.ArrowException):
            continue
        for i, s in enumerate(pair_samples(cols, reader)):
            if not (s.lost or s.bad):
                return f"{src.pairs} row {row0 + i} ({s.where})", s.key, s.parts
    check_run(run)
    raise DatagenError(f"{src.pairs}: no readable sample in any of its {len(urls)} shards")
