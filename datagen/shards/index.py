"""Pair samples by reference: a pair's row (the labels and where its two view JPEGs lie in the view
shards) -> the sample a pair shard holds, (key, {"img1.jpg", "img2.jpg", "json"}), byte for byte.

The pair index store (`datagen pair --store index`) writes no pair tar: pairs.parquet carries
INDEX_COLUMNS, and a reader builds each sample from it. The JSON comes from sample_jsons, the one
writer of a pair sample's JSON (the pair-shard writer uses it too), so both stores give the same
bytes. The JPEGs are read by offset (storage.RangeReader: os.pread through a few open files
locally, batched ranged requests remotely) and checked: inside the view shard's recorded size,
starting FF D8 FF and ending FF D9. A failed check is the data's fault (`bad`); a view shard that
cannot be read is `lost`.
"""
from __future__ import annotations

import json
from typing import Mapping, NamedTuple, Sequence

from datagen import DatagenError, storage

INDEX_COLUMNS = ("view1_shard", "view1_offset", "view1_size", "view2_shard", "view2_offset", "view2_size")
IMAGE_MEMBERS = ("img1.jpg", "img2.jpg")


def _values(v) -> list:
    """A column as a Python list: numpy arrays, pyarrow arrays and lists alike."""
    if isinstance(v, list):
        return v
    return v.tolist() if hasattr(v, "tolist") else v.to_pylist()


def sample_jsons(cols: Mapping[str, Sequence], names: Sequence[str]) -> list[bytes]:
    """Each row's JSON: the columns `names`, in that order, compact, UTF-8 (numpy or pyarrow columns;
    values converted to Python once per column)."""
    lists = [_values(cols[name]) for name in names]  # floats, ints, str; rotation/translation as lists
    dumps = json.JSONEncoder(ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode
    return [dumps(dict(zip(names, values))).encode("utf-8") for values in zip(*lists)]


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
            u = self._urls[rel] = storage.join(self.folder, rel)
        return u

    def read(self, refs: Sequence[tuple[str, int, int]]) -> list[tuple[bytes, str | None, DatagenError | None]]:
        """(bytes, bad, lost) for each (relpath, offset, size): bytes b"" unless the read and the
        checks passed."""
        out: list = [None] * len(refs)
        todo, where = [], []
        for i, (rel, off, size) in enumerate(refs):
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
                problem = jpeg_problem(data)
                out[i] = (b"", problem, None) if problem else (data, None, None)
        return out


def pair_samples(cols: Mapping[str, Sequence], reader: ViewReader, names: Sequence[str]) -> list[IndexSample]:
    """The samples of rows of pairs.parquet (`cols`: the columns `names` of the JSON, pair_id and
    INDEX_COLUMNS; numpy, pyarrow or lists), in row order."""
    keys = _values(cols["pair_id"])
    jsons = sample_jsons(cols, names)
    refs = {j: list(zip(*(_values(cols[f"view{j}_{c}"]) for c in ("shard", "offset", "size")))) for j in "12"}
    n = len(keys)
    got = reader.read(refs["1"] + refs["2"])
    out = []
    for i in range(n):
        views = (got[i], got[n + i])
        where = ", ".join(f"img{j} {rel}@{off}+{size}" for j, (rel, off, size) in
                          (("1", refs["1"][i]), ("2", refs["2"][i])))
        bad = "; ".join(f"{m}: {v[1]}" for m, v in zip(IMAGE_MEMBERS, views) if v[1]) or None
        lost = next(((reader.url(refs[j][i][0]), str(v[2])) for j, v in zip("12", views) if v[2]), None)
        parts = {"img1.jpg": views[0][0], "img2.jpg": views[1][0], "json": jsons[i]}
        out.append(IndexSample(keys[i], parts, where, bad, lost))
    return out
