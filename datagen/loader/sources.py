"""Where the shards are and how many samples each holds: a data folder (its pairs.parquet), a brace
pattern or list of shard URLs (counted by a header walk), or a {url: count} mapping.

A folder of the index store (`datagen pair --store index`: pairs.parquet has the view offsets, no
pair tar exists) gives the same virtual shards, planned from dataset.json, each with its first row
in pairs.parquet, and an IndexSource that tells the workers where to read; its view shards are
checked against the sizes dataset.json records before anything is read.

A folder's dataset.json, when there, must record a finished pair stage; its `pair.run` token is what
every sample is checked against (PairRun, check_run).

Every path goes through datagen.storage: local paths and file:// are local files, http(s) is
streamed, anything else (s3://, gs://, memory://) goes through fsspec.
"""
from __future__ import annotations

import os
import posixpath
from dataclasses import dataclass, field
from typing import Mapping, Sequence

from datagen import DatagenError, storage
from datagen.shards import manifest
from datagen.shards.layout import DATASET_JSON, PAIR_MEMBERS, PAIRS_PARQUET, SPLITS
from datagen.shards.pairs import INDEX_COLUMNS, REQUIRED_COLUMNS, TABLE_COLUMNS, open_part, part_paths, read_pairs, shard_plan
from datagen.shards.tar import TarError, tar_samples

# What a shard that cannot be read raises (storage turns remote errors into OSError/DatagenError).
READ_ERRORS = (OSError, TarError, DatagenError)


class DatasetChanged(DatagenError):
    """The folder is not the dataset the loader was built on (re-paired, pairs.parquet replaced):
    stop, never mix the two in one epoch."""


@dataclass(frozen=True)
class PairRun:
    """The pair run a folder's loader was built on (dataset.json `pair.run`): every sample carries
    its run's token and is checked against it; so is dataset.json when a shard cannot be read."""
    folder: str
    token: str | None  # None: the folder has no dataset.json (nothing recorded to check against)


def check_run(run: PairRun | None) -> None:
    """DatasetChanged unless dataset.json still records run.token as a finished pair run."""
    if run is None or run.token is None:
        return
    try:
        section = manifest.read_dataset(run.folder).get("pair")
    except DatagenError as e:  # gone, or unreadable mid-replacement
        raise DatasetChanged(f"{run.folder}: dataset.json changed while this loader read it ({e}); build a "
                             "new PairLoader") from None
    section = section if isinstance(section, dict) else {}
    now, status = section.get("run"), section.get("status", "complete")
    if now != run.token or status != "complete":
        raise DatasetChanged(f"{run.folder}: re-paired while this loader read it (pair run {run.token} -> "
                             f"{now} {status}); one epoch would mix two datasets: build a new PairLoader")


def folder_run(folder: str) -> tuple[dict, PairRun]:
    """dataset.json and the PairRun of a data folder; an unfinished pair stage is refused."""
    doc = manifest.check_finished(folder, "pair", what="the loader")
    token = (doc.get("pair") or {}).get("run") if doc else None
    if doc and not isinstance(token, str):
        raise DatagenError(f"{storage.join(folder, DATASET_JSON)}: the pair section records no run token; "
                           "rerun `datagen pair`")
    return doc, PairRun(os.fspath(folder), token)


@dataclass(frozen=True)
class Shard:
    url: str
    count: int  # samples
    row0: int = -1  # index store: the shard's first row in pairs.parquet


@dataclass(frozen=True)
class Corrupt:
    """A shard left out of the plan: found damaged by the header walk."""
    url: str
    readable: int  # complete samples before the damage
    problem: str


@dataclass(frozen=True)
class IndexSource:
    """An index-store folder, as a worker reads it (plain data: picklable)."""
    folder: str
    pairs: str  # pairs.parquet (the folder of parts; named in messages)
    split: str
    rows: int  # pairs.parquet's row count
    row_groups: tuple[int, ...]  # the first row of every row group of every part, in row order
    groups: tuple[tuple[int, int], ...]  # each row group's (part, row group in the part)
    parts: tuple[tuple[str, int], ...]  # each part's (url, rows): a changed part is refused
    shards: dict = field(default_factory=dict)  # virtual shard url -> (relpath, first row, count)
    view_sizes: dict = field(default_factory=dict)  # view shard relpath -> size (checked at construction)
    columns: tuple = (*TABLE_COLUMNS, *INDEX_COLUMNS)  # what its rows hold of these (no cameras: paired before them)


def missing_members(parts) -> str:
    """The required members a sample lacks, comma-separated ("" when complete)."""
    return ", ".join(p for p in PAIR_MEMBERS if p not in parts)


def folder_shards(folder: str, split: str) -> tuple[list[Shard], IndexSource | None, PairRun]:
    """The shards of `split` and their sample counts, from DIR/pairs.parquet; every shard it names
    must be there (checked with one listing per shard folder, where the storage can list). For an
    index-store folder, the virtual shards and the IndexSource (see index_shards). A folder whose
    dataset.json records an unfinished pair stage is refused."""
    path = storage.join(folder, PAIRS_PARQUET)
    doc, run = folder_run(folder)
    paths = part_paths(folder, doc)
    first = open_part(paths[0])
    if "view1_offset" in first.schema_arrow.names:
        parts = [(paths[0], first), *((p, open_part(p)) for p in paths[1:])]
        return (*index_shards(folder, split, parts, doc), run)
    table = read_pairs(folder, columns=["split", "shard", "index"], doc=doc)
    splits, shards, index = (table.column(c).to_pylist() for c in ("split", "shard", "index"))
    counts: dict[str, list[int]] = {}
    for s, sh, i in zip(splits, shards, index):
        if s == split:
            counts.setdefault(sh, []).append(i)
    if not counts:
        raise DatagenError(f"{path}: no pairs in split {split!r} (splits: {', '.join(sorted(set(splits)))})")
    out = []
    for sh in sorted(counts):
        storage.check_relpath(sh, "shard", path)
        idx = sorted(counts[sh])
        if idx != list(range(len(idx))):
            raise DatagenError(f"{path}: shard {sh}: indices are not 0..{len(idx) - 1}")
        out.append(Shard(storage.join(folder, sh), len(idx)))
    check_present(folder, sorted(counts), path)
    return out, None, run


def _split_counts(section: dict, where: str) -> tuple[dict[str, int], int]:
    try:
        n = {s: sum(int(v) for kind in section["counts"].get(s, {}).values() for v in kind.values()) for s in SPLITS}
        return n, int(section["params"]["shard_size"])
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise DatagenError(f"{where}: pair section lacks counts or params.shard_size ({e})") from e


def index_shards(folder: str, split: str, parts: list, doc: dict) -> tuple[list[Shard], IndexSource]:
    """An index-store folder's virtual shards, planned as the pair stage plans them
    (datagen.shards.pairs.shard_plan) from dataset.json's counts, so nothing reads all of
    pairs.parquet: its row count (its parts' footers) and the rows of its first and last row groups
    are checked here, every row a worker reads is checked there. Every view shard dataset.json
    records (`pair.view_shards`, else `render.shards`) must be there with its recorded size.
    `parts`: [(url, ParquetFile)] of pairs.parquet's parts."""
    path, where = storage.join(folder, PAIRS_PARQUET), storage.join(folder, DATASET_JSON)
    section = doc.get("pair")
    if not isinstance(section, dict):
        raise DatagenError(f"{where}: no pair section, but {path} is an index store's (view offsets)")
    if (section.get("params") or {}).get("store") != "index":
        store = (section.get("params") or {}).get("store", "shards")
        raise DatagenError(f"{where}: the pair section records the {store!r} store, but {path} has the index "
                           "store's columns; rerun `datagen pair`")
    for url, pf in parts:
        missing = [c for c in (*REQUIRED_COLUMNS, *INDEX_COLUMNS) if c not in pf.schema_arrow.names]
        if missing:
            raise DatagenError(f"{url}: missing column(s) {', '.join(missing)}")
    columns = tuple(c for c in (*TABLE_COLUMNS, *INDEX_COLUMNS) if c in parts[0][1].schema_arrow.names)
    n, shard_size = _split_counts(section, where)
    rows = sum(pf.metadata.num_rows for _, pf in parts)
    if rows != sum(n.values()):
        raise DatagenError(f"{path}: {rows} rows, but {where} counts {sum(n.values())} pairs; "
                           "rerun `datagen pair`")
    plan = [(p.split, p.rel, p.row0, p.count) for p in shard_plan(n, shard_size)]
    if section.get("planned_shards") is not None and int(section["planned_shards"]) != len(plan):
        raise DatagenError(f"{where}: planned_shards {section['planned_shards']}, but counts and shard_size "
                           f"make {len(plan)}")
    starts, groups, row = [], [], 0  # every row group's first row, and (part, group in it)
    for i, (_, pf) in enumerate(parts):
        for g in range(pf.metadata.num_row_groups):
            starts.append(row)
            groups.append((i, g))
            row += pf.metadata.row_group(g).num_rows
    for k in sorted({0, len(groups) - 1} if groups else ()):
        i, g = groups[k]
        check_plan_rows(path, parts[i][1].read_row_group(g, columns=["split", "shard", "index"], use_threads=False),
                        starts[k], plan)
    mine = [(rel, r0, c) for s, rel, r0, c in plan if s == split]
    if not mine:
        raise DatagenError(f"{path}: no pairs in split {split!r} (counts: {', '.join(f'{s} {n[s]}' for s in SPLITS)})")
    records = section.get("view_shards")
    name = "pair.view_shards"
    if records is None:
        records, name = (doc.get("render") or {}).get("shards"), "render.shards"
    sizes = check_view_shards(folder, records, f"{where} ({name})")
    shards = [Shard(storage.join(folder, rel), c, r0) for rel, r0, c in mine]
    src = IndexSource(os.fspath(folder), path, split, rows, tuple(starts), tuple(groups),
                      tuple((url, pf.metadata.num_rows) for url, pf in parts),
                      {sh.url: (rel, sh.row0, sh.count) for sh, (rel, _, _) in zip(shards, mine)}, sizes, columns)
    return shards, src


def check_plan_rows(path: str, table, row0: int, plan: Sequence[tuple[str, str, int, int]]) -> None:
    """Rows row0... of pairs.parquet (columns split, shard, index) are where the plan puts them."""
    import bisect

    firsts = [p[2] for p in plan]
    cols = [table.column(c).to_pylist() for c in ("split", "shard", "index")]
    for i, (s, sh, ix) in enumerate(zip(*cols)):
        k = bisect.bisect_right(firsts, row0 + i) - 1
        want = plan[k][:2] + (row0 + i - plan[k][2],) if k >= 0 else None
        if want is None or (s, sh, ix) != want:
            said = f"{want[0]} {want[1]} #{want[2]}" if want else "nothing"
            raise DatagenError(f"{path}: row {row0 + i} is {s} {sh} #{ix}, the shard plan says {said}; the "
                               "file changed since it was paired (rerun `datagen pair`)")


def check_view_shards(folder: str, records, where: str) -> dict[str, int]:
    """{relpath: size} of the view shards `records` ([{path, size, ...}]) name, each checked to be in
    `folder` with that size: one listing per folder where the storage can list, a stat per file
    otherwise (http). DatagenError naming the first missing or resized one."""
    if not isinstance(records, list) or not records:
        raise DatagenError(f"{where}: no view shard records to check the index store's offsets against")
    sizes: dict[str, int] = {}
    for r in records:
        try:
            sizes[storage.check_relpath(r["path"], "view shard", where)] = int(r["size"])
        except (KeyError, TypeError, ValueError) as e:
            raise DatagenError(f"{where}: view shard record {r!r} lacks path or size") from e
    by_dir: dict[str, list[str]] = {}
    for rel in sizes:
        by_dir.setdefault(posixpath.dirname(rel), []).append(rel)
    for d, rels in sorted(by_dir.items()):
        there = storage.join(folder, d) if d else os.fspath(folder)
        if storage.is_http(there):
            found = {}
            for rel in rels:
                try:
                    found[posixpath.basename(rel)] = storage.size(storage.join(folder, rel))
                except DatagenError:
                    pass
        else:
            found = storage.list_sizes(there)
        for rel in sorted(rels):
            got = found.get(posixpath.basename(rel))
            if got is None:
                raise DatagenError(f"{storage.join(folder, rel)}: named in {where}, but not there")
            if got != sizes[rel]:
                raise DatagenError(f"{storage.join(folder, rel)}: {got} bytes, {where} records {sizes[rel]}: "
                                   "changed since it was paired, so the pairs' offsets would point at other "
                                   "bytes; rerun `datagen render` and `datagen pair`")
    return sizes


def check_present(folder: str, rels: Sequence[str], manifest: str) -> None:
    """DatagenError naming the first shard `manifest` lists that is not in `folder` (http(s)
    cannot list: there a missing shard shows when read, as a corrupt one)."""
    if storage.is_http(folder):
        return
    by_dir: dict[str, list[str]] = {}
    for rel in rels:
        d, name = posixpath.split(rel)
        by_dir.setdefault(d, []).append(name)
    for d, names in sorted(by_dir.items()):
        where = storage.join(folder, d) if d else os.fspath(folder)
        present = set(storage.listdir(where))  # [] when the folder is gone
        lost = [n for n in names if n not in present]
        if lost:
            more = f" and {len(lost) - 1} more of its {len(names)} shards" if len(lost) > 1 else ""
            gone = f"{where} is missing or empty" if not present else "not there"
            raise DatagenError(f"{storage.join(where, lost[0])}{more}: named in {manifest}, but {gone}")


def expand_urls(source: str | os.PathLike | Sequence) -> list[str]:
    """Shard URLs from a brace pattern ("pairs/train-{000000..000009}.tar") or a list of them."""
    import braceexpand

    items = [source] if isinstance(source, (str, os.PathLike)) else list(source)
    return [u for item in items for u in braceexpand.braceexpand(os.fspath(item))]


def scan_shard(url: str) -> tuple[int, str | None]:
    """(complete samples, problem or None) from a header walk (data is seeked over where it can be):
    the first sample that is not whole (a member missing, repeated or interleaved) ends the count."""
    n = 0
    try:
        with storage.open_stream(url) as f:
            for key, parts, problem in tar_samples(f, read=False):
                problem = problem or (missing_members(parts) and f"sample {key} lacks {missing_members(parts)}")
                if problem:
                    return n, problem
                n += 1
    except READ_ERRORS as e:
        return n, f"{type(e).__name__}: {e}"
    return n, None


def resolve(source, split: str) -> tuple[list[Shard], list[Corrupt], IndexSource | None, PairRun | None]:
    """The shards of `source` with their counts, those left out as corrupt (count 0 in the plan),
    for an index-store folder where its samples are, and for a folder its pair run.

    A string without a brace and not ending in .tar is a data folder (local, file:// or a URL)."""
    if isinstance(source, Mapping):
        return [Shard(os.fspath(u), int(n)) for u, n in source.items()], [], None, None
    if isinstance(source, (str, os.PathLike)):
        s = os.fspath(source)
        if "{" not in s and not s.endswith(".tar"):
            if not storage.is_url(s) and not storage.path(s).is_dir():
                raise DatagenError(f"{s}: not a data folder or a shard path")
            shards, index, run = folder_shards(s, split)
            return shards, [], index, run
    urls = expand_urls(source)
    if not urls:
        raise DatagenError(f"{source}: no shards")
    shards, corrupt = [], []
    for u in urls:
        n, problem = scan_shard(u)
        if problem:
            corrupt.append(Corrupt(u, n, problem))
            n = 0
        shards.append(Shard(u, n))
    return shards, corrupt, None, None
