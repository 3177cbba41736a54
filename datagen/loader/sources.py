"""Where the shards are and how many samples each holds: a data folder (its pairs.parquet), a brace
pattern or list of shard URLs (counted by a header walk), or a {url: count} mapping.

Every path goes through datagen.storage: local paths and file:// are local files, http(s) is
streamed, anything else (s3://, gs://, memory://) goes through fsspec.
"""
from __future__ import annotations

import io
import os
import posixpath
from dataclasses import dataclass
from typing import Mapping, Sequence

from datagen import DatagenError, storage
from datagen.shards.layout import PAIR_MEMBERS, PAIRS_PARQUET
from datagen.shards.manifest import check_table_version
from datagen.shards.tar import TarError, split_name, tar_members

# What a shard that cannot be read raises (storage turns remote errors into OSError/DatagenError).
READ_ERRORS = (OSError, TarError, DatagenError)


@dataclass(frozen=True)
class Shard:
    url: str
    count: int  # samples


@dataclass(frozen=True)
class Corrupt:
    """A shard left out of the plan: found damaged by the header walk."""
    url: str
    readable: int  # complete samples before the damage
    problem: str


def missing_members(parts) -> str:
    """The required members a sample lacks, comma-separated ("" when complete)."""
    return ", ".join(p for p in PAIR_MEMBERS if p not in parts)


def folder_shards(folder: str, split: str) -> list[Shard]:
    """The shards of `split` and their sample counts, from DIR/pairs.parquet; every shard it names
    must be there (checked with one listing per shard folder, where the storage can list)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = storage.join(folder, PAIRS_PARQUET)
    try:
        with storage.open_stream(path) as f:
            table = pq.read_table(io.BytesIO(f.read()), columns=["split", "shard", "index"], use_threads=False)
    except (OSError, DatagenError, pa.ArrowException, KeyError) as e:
        raise DatagenError(f"{path}: cannot read pair manifest: {e}") from e
    check_table_version(path, table, kind="pairs")
    splits, shards, index = (table.column(c).to_pylist() for c in ("split", "shard", "index"))
    counts: dict[str, list[int]] = {}
    for s, sh, i in zip(splits, shards, index):
        if s == split:
            counts.setdefault(sh, []).append(i)
    if not counts:
        raise DatagenError(f"{path}: no pairs in split {split!r} (splits: {', '.join(sorted(set(splits)))})")
    out = []
    for sh in sorted(counts):
        idx = sorted(counts[sh])
        if idx != list(range(len(idx))):
            raise DatagenError(f"{path}: shard {sh}: indices are not 0..{len(idx) - 1}")
        out.append(Shard(storage.join(folder, sh), len(idx)))
    check_present(folder, sorted(counts), path)
    return out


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
    """(complete samples, problem or None) from a header walk (data is seeked over where it can be)."""
    n, key, exts = 0, None, set()
    try:
        with storage.open_stream(url) as f:
            for m in tar_members(f):
                k, ext = split_name(m.name) if m.is_file else (None, None)
                if k is None:
                    continue
                if k != key:
                    if key is not None:
                        if missing_members(exts):
                            return n, f"sample {key} lacks {missing_members(exts)}"
                        n += 1
                    key, exts = k, set()
                exts.add(ext.lower())
    except READ_ERRORS as e:
        return n, f"{type(e).__name__}: {e}"
    if key is not None:
        if missing_members(exts):
            return n, f"sample {key} lacks {missing_members(exts)}"
        n += 1
    return n, None


def resolve(source, split: str) -> tuple[list[Shard], list[Corrupt]]:
    """The shards of `source` with their counts, and those left out as corrupt (count 0 in the plan).

    A string without a brace and not ending in .tar is a data folder (local, file:// or a URL)."""
    if isinstance(source, Mapping):
        return [Shard(os.fspath(u), int(n)) for u, n in source.items()], []
    if isinstance(source, (str, os.PathLike)):
        s = os.fspath(source)
        if "{" not in s and not s.endswith(".tar"):
            if not storage.is_url(s) and not storage.path(s).is_dir():
                raise DatagenError(f"{s}: not a data folder or a shard path")
            return folder_shards(s, split), []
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
    return shards, corrupt
