"""Pair samples by reference: a pair's row (the labels and where its two view JPEGs lie in the view
shards) -> the sample a pair shard holds, (key, {"img1.jpg", "img2.jpg", "json"}), byte for byte.

The pair index store (`datagen pair --store index`) writes no pair tar: pairs.parquet carries
INDEX_COLUMNS (datagen.shards.pairs), and a reader builds each sample from it. The JSON comes from
sample_jsons, the one writer of a pair sample's JSON (the pair-shard writer uses it too), so both
stores give the same bytes. The JPEGs are read by offset (storage.RangeReader: os.pread through a few open files
locally, batched ranged requests remotely) and checked: a path inside the folder, inside the view
shard's recorded size, starting FF D8 FF and ending FF D9, and its zlib.crc32 the one the row
records (`view{1,2}_crc32`, copied from views.parquet when the pairs were drawn). A failed check is
the data's fault (`bad`); a view shard that cannot be read is `lost`. ViewReader is the one reader
of views by offset: the loader's index store, export, preview and the SIFT baseline read through it.
"""
from __future__ import annotations

import json
import math
import zlib
from typing import Mapping, NamedTuple, Sequence

from datagen import DatagenError, storage
from datagen.shards.pairs import TABLE_COLUMNS

IMAGE_MEMBERS = ("img1.jpg", "img2.jpg")


def _values(v) -> list:
    """A column as a Python list: numpy arrays, pyarrow arrays and lists alike."""
    if isinstance(v, list):
        return v
    return v.tolist() if hasattr(v, "tolist") else v.to_pylist()


def sample_jsons(cols: Mapping[str, Sequence], names: Sequence[str] = TABLE_COLUMNS, *, strict: bool = True) -> list:
    """Each row's JSON: the columns `names` (pairs.parquet's), in that order, compact, UTF-8 (numpy
    or pyarrow columns; values converted to Python once per column). Not `strict` (rows read back from a file): a row
    that cannot be JSON (a NaN or null label) is its problem as a str instead of bytes."""
    lists = [_values(cols[name]) for name in names]  # floats, ints, str; rotation/translation as lists
    dumps = json.JSONEncoder(ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode
    if strict:
        return [dumps(dict(zip(names, values))).encode("utf-8") for values in zip(*lists)]
    out = []
    for values in zip(*lists):
        row = dict(zip(names, values))
        try:
            out.append(dumps(row).encode("utf-8"))
        except (ValueError, TypeError) as e:  # NaN/inf: "Out of range float values are not JSON compliant"
            out.append(f"its row cannot be a sample's JSON ({_not_json(row) or e})")
    return out


def _not_json(row: dict) -> str | None:
    """The first column of `row` holding a non-finite number."""
    for name, v in row.items():
        for x in (v if isinstance(v, list) else [v]):
            if isinstance(x, float) and not math.isfinite(x):
                return f"{name} holds {x}"
    return None


def crc_problem(data: bytes, want) -> str | None:
    """Why `data` is not the view whose checksum is `want` (zlib.crc32), or None."""
    if type(want) is not int or not 0 <= want < 1 << 32:
        return f"no valid crc32 recorded for it ({want!r})"
    got = zlib.crc32(data)
    if got != want:
        return f"crc32 {got:08x}, its manifest records {want:08x}: other bytes than the view it names"
    return None


def ref_problem(rel, off, size) -> str | None:
    """Why (view shard relpath, offset, size) from a manifest row cannot be read, or None."""
    why = storage.relpath_problem(rel)
    if why:
        return f"view shard {rel!r} is not a path inside the dataset folder ({why})"
    if type(off) is not int or type(size) is not int:
        return f"offset {off!r} and size {size!r} are not integers"
    return None


def jpeg_problem(data: bytes) -> str | None:
    """Why `data` is not one whole JPEG as datagen writes it (SOI then a marker, EOI last), or None.
    A shifted offset fails this with near certainty; a changed byte inside the image need not."""
    if len(data) < 4 or data[:3] != b"\xff\xd8\xff":
        return f"not a JPEG (starts {data[:3].hex(' ') or 'empty'})"
    if data[-2:] != b"\xff\xd9":
        return f"not a whole JPEG (ends {data[-2:].hex(' ')}, not ff d9)"
    return None


class IndexSample(NamedTuple):
    key: str  # the pair_id: the sample's key in a pair shard
    parts: dict  # {"img1.jpg", "img2.jpg", "json": bytes}; an image is b"" when bad or lost
    where: str  # "img1 views/views-000001.tar@1536+4403, img2 ...": for messages
    bad: str | None  # the data's fault: a view's bytes are not a whole JPEG or lie outside its shard
    lost: tuple[str, str] | None  # (view shard URL, why): a view shard that could not be read


class ViewReader:
    """View JPEGs of one data folder by (view shard relpath, offset, size).

    `sizes` (relpath -> bytes, as recorded in dataset.json): when given, a reference to a view shard
    it lacks is a DatagenError (the manifests disagree), and a range past the recorded size is bad
    data. One per worker (open files are its own); close() when done."""

    def __init__(self, folder, sizes: Mapping[str, int] | None = None, max_open: int = 16):
        self.folder = folder
        self.sizes = dict(sizes) if sizes is not None else None
        self.ranges = storage.RangeReader(max_open)
        self._urls: dict[str, str] = {}

    def __enter__(self) -> "ViewReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.ranges.close()

    def url(self, rel: str) -> str:
        u = self._urls.get(rel)
        if u is None:
            storage.check_relpath(rel, "view shard", f"{self.folder}: a manifest row")
            u = self._urls[rel] = storage.join(self.folder, rel)
        return u

    def read(self, refs: Sequence[tuple[str, int, int, int]]) -> list[tuple[bytes, str | None, DatagenError | None]]:
        """(bytes, bad, lost) for each (relpath, offset, size, crc32): bytes b"" unless the read and
        every check passed (a path inside the folder, inside the shard, a whole JPEG, the crc32)."""
        out: list = [None] * len(refs)
        todo, where = [], []
        for i, (rel, off, size, _) in enumerate(refs):
            if type(off) is not int or type(size) is not int or (rel not in self._urls and ref_problem(rel, off, size)):
                out[i] = (b"", ref_problem(rel, off, size), None)  # (a path already read passed the check)
                continue
            if self.sizes is not None:
                total = self.sizes.get(rel)
                if total is None:
                    raise DatagenError(f"{self.url(rel)}: a pair refers to it, but dataset.json records no "
                                       "such view shard")
                if off < 0 or size < 1 or off + size > total:
                    out[i] = (b"", f"bytes {off}..{off + size} lie outside the {total}-byte view shard", None)
                    continue
            todo.append((self.url(rel), off, size))
            where.append(i)
        for i, data in zip(where, self.ranges.read_many(todo)):
            if isinstance(data, DatagenError):
                out[i] = (b"", None, data)
            else:
                problem = jpeg_problem(data) or crc_problem(data, refs[i][3])
                out[i] = (b"", problem, None) if problem else (data, None, None)
        return out


def pair_samples(cols: Mapping[str, Sequence], reader: ViewReader,
                 names: Sequence[str] = TABLE_COLUMNS) -> list[IndexSample]:
    """The samples of rows of pairs.parquet (`cols`: the columns `names` of the JSON, pair_id,
    INDEX_COLUMNS and CRC_COLUMNS; numpy, pyarrow or lists), in row order. A row whose values cannot
    be read (a null offset or shard, a NaN label: a hand-edited file) is a bad sample."""
    keys = _values(cols["pair_id"])
    # rows paired before the cameras have no CAMERA_COLUMNS: their JSON has none (as their tars')
    jsons = sample_jsons(cols, [n for n in names if n in cols], strict=False)
    refs = {j: list(zip(*(_values(cols[f"view{j}_{c}"]) for c in ("shard", "offset", "size", "crc32"))))
            for j in "12"}
    n = len(keys)
    got = reader.read(refs["1"] + refs["2"])
    out = []
    for i in range(n):
        views = (got[i], got[n + i])
        where = ", ".join(f"img{j} {rel}@{off}+{size}" for j, (rel, off, size, _) in
                          (("1", refs["1"][i]), ("2", refs["2"][i])))
        bad = [f"{m}: {v[1]}" for m, v in zip(IMAGE_MEMBERS, views) if v[1]]
        if isinstance(jsons[i], str):
            bad.append(jsons[i])
        lost = next(((reader.url(refs[j][i][0]), str(v[2])) for j, v in zip("12", views) if v[2]), None)
        parts = {"img1.jpg": views[0][0], "img2.jpg": views[1][0], "json": jsons[i] if not bad else b""}
        out.append(IndexSample(keys[i], parts, where, "; ".join(bad) or None, lost))
    return out
