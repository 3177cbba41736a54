"""The pair schema: pairs.parquet's columns and types, pair ids, the shard plan, the folder of parts.

One definition for every writer and reader of pairs (the pair stage and its units, the loader,
verify, export, stats, preview, eval, the SIFT baseline), beside the views schema (layout.py).

A split's pairs are numbered 0, 1, ... in its shuffled order (the position); a pair's id is
`<split>-<position, 8 digits>` and shard k of a split holds positions k*shard_size .. (k+1)*shard_size
- 1 (`shard_plan`). pairs.parquet holds the train rows, then the test rows, each in position order.

pairs.parquet is a folder of parts, the Spark/Hive layout (`pairs.parquet/part-00000.parquet`, ...:
pyarrow.dataset, pandas and duckdb read it as one table): part k of a split holds PART_ROWS of its
rows (the last fewer), in row groups of GROUP_ROWS, numbered across both splits in row order, so
the parts never depend on how the work was split. Each part carries the format stamp
(datagen_format_version, datagen_kind = pairs); dataset.json's `pair.pairs_parquet` records each
part's rows, size and sha256, and the folder's sha256 (`folder_sha256`). A single-file
pairs.parquet (the layout before the parts) is refused with a line saying how to rewrite it.
"""
from __future__ import annotations

import hashlib
import io
import re
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from datagen import FORMAT_VERSION, DatagenError, geometry as geo, storage
from datagen.shards import manifest
from datagen.shards.layout import PAIRS_DIR, PAIRS_KIND, PAIRS_PARQUET, SPLITS, VIEW_CAMERA_COLUMNS
from datagen.shards.tar import sha256_file, shard_name

_STR, _F64, _I64, _VEC = pa.string(), pa.float64(), pa.int64(), pa.list_(pa.float64())
# The labels of a pair, in pairs.parquet and in every sample's JSON (then `shard` and `index`).
LABEL_SCHEMA = pa.schema([
    ("pair_id", _STR), ("view1", _STR), ("view2", _STR), ("pano1", _STR), ("pano2", _STR), ("scene1", _STR),
    ("scene2", _STR), ("split", _STR), ("yaw1_deg", _F64), ("yaw2_deg", _F64), ("world_yaw1_deg", _F64),
    ("world_yaw2_deg", _F64), ("pitch1_deg", _F64), ("pitch2_deg", _F64), ("rel_yaw_deg", _F64),
    ("rel_yaw_bin", _I64), ("pitch1_bin", _I64), ("pitch2_bin", _I64), ("rotation", _VEC), ("angle_deg", _F64),
    ("overlap", _STR), ("overlap12", _F64), ("overlap21", _F64), ("translation", _VEC), ("translation_m", _F64),
    *((f"{name}{k}{unit}", t) for k in "12" for name, unit, t in (
        ("camera", "_model", _STR), ("fx", "", _F64), ("fy", "", _F64), ("cx", "", _F64), ("cy", "", _F64),
        ("camera", "_params", _VEC), ("width", "", _I64), ("height", "", _I64), ("roll", "_deg", _F64),
        ("gravity", "", _VEC))),
])
LABEL_COLUMNS = tuple(LABEL_SCHEMA.names)
# Each view's camera in a pair (the names datagen.loader.letterbox.sample_camera reads): view k's
# camera{k}_model, fx{k}, fy{k}, cx{k}, cy{k}, camera{k}_params, width{k}, height{k}, roll{k}_deg,
# gravity{k}, copied from its views.parquet row (CAMERA_VIEW_COLUMN names the column of each).
CAMERA_COLUMNS = LABEL_COLUMNS[LABEL_COLUMNS.index("camera1_model"):]
CAMERA_VIEW_COLUMN = {name: VIEW_CAMERA_COLUMNS[i % len(VIEW_CAMERA_COLUMNS)] for i, name in enumerate(CAMERA_COLUMNS)}
# A pair's two views' checksums (views.parquet's crc32): in pairs.parquet and in every sample's JSON
# (both stores), so a sample's images can be checked wherever they were read from.
CRC_COLUMNS = ("view1_crc32", "view2_crc32")
# The pair run's token (dataset.json `pair.run`) in every row and sample: a reader that meets another
# one knows the folder was re-paired under it (datagen.loader stops).
RUN_COLUMN = "pair_run"
# pairs.parquet's columns and every sample's JSON: the labels, where the pair goes, its views'
# checksums and the run token.
TABLE_SCHEMA = pa.schema([*LABEL_SCHEMA, ("shard", _STR), ("index", _I64), *((c, _I64) for c in CRC_COLUMNS),
                          (RUN_COLUMN, _STR)])
TABLE_COLUMNS = tuple(TABLE_SCHEMA.names)
# The overlap as fractions (datagen.pairs.fractions): the share of view 1's pixels whose rays land
# inside view 2's image, and the reverse (every lens model); null where a view has no camera.
FRACTION_COLUMNS = ("overlap12", "overlap21")
# What a reader requires of pairs.parquet: datasets paired before the cameras lack CAMERA_COLUMNS
# (their samples carry no camera; the loader says so when asked for intrinsics or fields), those
# paired before the fractions lack FRACTION_COLUMNS.
REQUIRED_COLUMNS = tuple(c for c in TABLE_COLUMNS if c not in CAMERA_COLUMNS and c not in FRACTION_COLUMNS)
# The index store's extra columns: where each view's JPEG lies in the view shards.
INDEX_SCHEMA = pa.schema([(f"view{j}_{c}", t) for j in "12" for c, t in (("shard", _STR), ("offset", _I64),
                                                                           ("size", _I64))])
INDEX_COLUMNS = tuple(INDEX_SCHEMA.names)


# A pair's kind: two views of one panorama (pure rotation) or of two (rotation and translation).
KINDS = ("same", "cross")
SAME, CROSS = 0, 1


# --- values ---

def list_column(v: np.ndarray) -> pa.Array:
    """An (n, k) float array as a list<double> column (rotation: k = 9, translation: k = 3)."""
    flat = np.ascontiguousarray(v, dtype=np.float64)
    offsets = np.arange(0, flat.size + 1, max(1, flat.shape[1]), dtype=np.int32)[:len(flat) + 1]
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat.reshape(-1)))


def empty_batch(schema: pa.Schema) -> pa.RecordBatch:
    """A record batch of no rows, made afresh (an empty slice would carry its parent's buffers)."""
    return pa.RecordBatch.from_arrays([pa.array([], f.type) for f in schema], schema=schema)


# An overlap class's code: its index in geometry.OVERLAP_CLASSES (large 0, small 1, none 2).
OVERLAP_CODE = {name: i for i, name in enumerate(geo.OVERLAP_CLASSES)}


def overlap_names(codes: np.ndarray) -> pa.Array:
    """Overlap class names of codes 0, 1, 2 (indices into geometry.OVERLAP_CLASSES)."""
    return pa.array(geo.OVERLAP_CLASSES, _STR).take(pa.array(np.asarray(codes, np.int64)))


def overlap_codes(overlap) -> np.ndarray:
    """The code (index into geometry.OVERLAP_CLASSES) of each class name; codes pass through."""
    a = np.asarray(overlap)
    if a.dtype.kind not in "USO":
        return a.astype(np.int64)
    try:
        return np.array([OVERLAP_CODE[str(x)] for x in a.ravel()], np.int64).reshape(a.shape)
    except KeyError as e:
        raise DatagenError(f"unknown overlap class {e.args[0]!r}; expected one of {geo.OVERLAP_CLASSES}") from None


def counts_doc(counts: np.ndarray) -> dict:
    """split -> kind -> overlap class -> pairs (dataset.json's `pair.counts`), from an array (2, 2, 3)."""
    c = np.asarray(counts, np.int64)
    return {split: {kind: dict(zip(geo.OVERLAP_CLASSES, c[s, k].tolist())) for k, kind in enumerate(KINDS)}
            for s, split in enumerate(SPLITS)}


# --- the shard plan ---

@dataclass(frozen=True)
class Planned:
    """One shard (or part) of the plan: its rows are positions pos0 .. pos0 + count - 1 of `split`,
    rows row0 .. of pairs.parquet."""
    split: str
    rel: str
    row0: int
    pos0: int
    count: int


def shard_plan(counts: Mapping[str, int], shard_size: int) -> list[Planned]:
    """Every pair shard of splits with `counts` pairs: train then test, each in position order."""
    plan, row = [], 0
    for split in SPLITS:
        n = int(counts.get(split, 0))
        for k in range(-(-n // shard_size)):
            plan.append(Planned(split, f"{PAIRS_DIR}/{shard_name(split, k)}", row + k * shard_size, k * shard_size,
                                min(shard_size, n - k * shard_size)))
        row += n
    return plan


def table_columns(labels: pa.Table, split: str, pos0: int, shard_size: int, run: str) -> pa.Table:
    """pairs.parquet's columns (TABLE_COLUMNS) for label rows of one split at positions pos0...: the
    pair ids, shards and indices of the plan, and the run token; `labels` holds the other columns."""
    k = np.arange(pos0, pos0 + labels.num_rows)
    first = int(k[0]) // shard_size if len(k) else 0
    names = [f"{PAIRS_DIR}/{shard_name(split, i)}" for i in range(first, int(k[-1]) // shard_size + 1)] if len(k) else []
    cols = {"pair_id": pa.array([f"{split}-{i:08d}" for i in k.tolist()], _STR),
            "shard": pa.array(names, _STR).take(pa.array(k // shard_size - first)),
            "index": pa.array(k % shard_size, _I64), RUN_COLUMN: pa.array([run] * len(k), _STR)}
    return pa.table({n: cols[n] if n in cols else labels.column(n) for n in TABLE_COLUMNS})


# --- the folder of parts ---

PART_ROWS = 1 << 18   # rows of a split per part: fixed, so the parts never depend on the units
GROUP_ROWS = 1 << 16  # rows per row group (a reader by offset reads one at a time)
PART_NAME = re.compile(r"part-(\d{5,})\.parquet")


def part_name(k: int) -> str:
    return f"{PAIRS_PARQUET}/part-{k:05d}.parquet"


def part_plan(counts: Mapping[str, int]) -> list[Planned]:
    """The parts of pairs.parquet: PART_ROWS of a split each; one empty part when there is no pair
    (so a reader still finds the columns)."""
    plan = shard_plan(counts, PART_ROWS) or [Planned(SPLITS[0], "", 0, 0, 0)]
    return [Planned(p.split, part_name(k), p.row0, p.pos0, p.count) for k, p in enumerate(plan)]


def part_metadata() -> dict:
    return {manifest.VERSION_KEY: str(FORMAT_VERSION).encode(), manifest.KIND_KEY: PAIRS_KIND.encode()}


class _Hashing(io.RawIOBase):
    """A write-only file that hashes what passes through (the part's sha256 without reading it again)."""

    def __init__(self, f):
        self.f, self.sha, self.n = f, hashlib.sha256(), 0

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:
        self.sha.update(b)
        self.n += len(b)
        self.f.write(b)
        return len(b)

    def tell(self) -> int:
        return self.n


def write_part(path, schema: pa.Schema, groups: Iterable[pa.Table]) -> dict:
    """One part, atomically: `groups` (tables of `schema`'s columns, GROUP_ROWS rows each but the last)
    as its row groups, stamped; {rows, size, sha256}."""
    schema = schema.with_metadata(part_metadata())
    rows = 0
    with storage.atomic_write(path) as f:
        out = _Hashing(f)
        with pq.ParquetWriter(out, schema, compression="zstd") as writer:
            for t in groups:
                writer.write_table(t.replace_schema_metadata(schema.metadata), row_group_size=GROUP_ROWS)
                rows += t.num_rows
            if not rows:  # no pair at all: a part with the columns and no row
                writer.write_table(schema.empty_table())
    return {"rows": rows, "size": out.n, "sha256": out.sha.hexdigest()}


def folder_sha256(parts: Sequence[Mapping]) -> str:
    """The folder's sha256: of the lines `sha256sum` prints for its parts in order ("<hex>  <name>\\n"),
    so `sha256sum part-*.parquet | sha256sum` inside pairs.parquet/ gives it too."""
    lines = "".join(f"{p['sha256']}  {p['path'].rsplit('/', 1)[-1]}\n" for p in parts)
    return hashlib.sha256(lines.encode("utf-8")).hexdigest()


def parts_sha256(data_dir, doc: Mapping | None = None) -> str:
    """The folder's sha256 (folder_sha256) of the parts DIR/pairs.parquet holds, each hashed now."""
    return folder_sha256([{"path": p, "sha256": sha256_file(p)} for p in part_paths(data_dir, doc)])


def _old_layout(path, data_dir) -> DatagenError:
    return DatagenError(f"{path}: a single file, the layout before pairs.parquet became a folder of parts; "
                        f"rerun `datagen pair {data_dir}` with its options (dataset.json's pair.params; it keeps "
                        "the pair shards) or with --overwrite")


def single_file(path) -> bool:
    """Whether DIR/pairs.parquet is one file (the layout before the folder of parts)."""
    if storage.is_url(path):
        if storage.is_http(path):
            return False
        fs, p = storage.filesystem(path)
        fs.invalidate_cache(p)
        return bool(fs.isfile(p))
    return storage.local_path(path).is_file()


def remove_pairs_table(data_dir) -> None:
    """Delete DIR/pairs.parquet: a single file, or the folder's parts and a killed writer's temporaries
    (then the folder, when nothing else is in it). Never through a link."""
    path = storage.join(data_dir, PAIRS_PARQUET)
    storage.refuse_link(path)
    if single_file(path):
        storage.remove(path)
        return
    for name in storage.listdir(path, temporary=True):
        if PART_NAME.fullmatch(name) or storage.is_temporary(name):
            storage.remove(storage.join(path, name))
    if not storage.is_url(path) and storage.local_path(path).is_dir() and not any(storage.local_path(path).iterdir()):
        storage.local_path(path).rmdir()


def part_paths(data_dir, doc: Mapping | None = None) -> list[str]:
    """The parts of DIR/pairs.parquet in row order: those dataset.json records (`doc`, read when None),
    else those the folder holds (part-NNNNN.parquet; over http, part-00000, part-00001, ... up to the
    first that is not there). A DatagenError for no pairs.parquet, a
    single-file one, or a folder without parts."""
    path = storage.join(data_dir, PAIRS_PARQUET)
    doc = manifest.read_dataset(data_dir) if doc is None else doc
    section = doc.get("pair") if isinstance(doc.get("pair"), dict) else {}
    record = section.get("pairs_parquet")
    if isinstance(record, dict) and isinstance(record.get("parts"), list):
        where = f"{manifest.dataset_path(data_dir)} (pair.pairs_parquet)"
        out = []
        for p in record["parts"]:
            rel = storage.check_relpath(p.get("path") if isinstance(p, dict) else None, "pairs.parquet part", where)
            if not rel.startswith(PAIRS_PARQUET + "/") or not PART_NAME.fullmatch(rel[len(PAIRS_PARQUET) + 1:]):
                raise DatagenError(f"{where}: {rel!r} is not a part of {PAIRS_PARQUET}")
            out.append(storage.join(data_dir, rel))
        return out
    if "pairs_parquet_sha256" in section or single_file(path):
        raise _old_layout(path, data_dir)
    if not storage.exists(path):
        raise DatagenError(f"{path}: does not exist (run `datagen pair` first)")
    if storage.is_http(path):  # http cannot list a folder: the parts are numbered from 0 without a gap
        out = []
        while storage.exists(storage.join(data_dir, part_name(len(out)))):
            out.append(storage.join(data_dir, part_name(len(out))))
        if not out:
            raise DatagenError(f"{path}: holds no part (part-00000.parquet); rerun `datagen pair`")
        return out
    names = [n for n in storage.listdir(path) if PART_NAME.fullmatch(n)]
    if not names:
        raise DatagenError(f"{path}: holds no part (part-NNNNN.parquet); rerun `datagen pair`")
    return [storage.join(path, n) for n in names]


def open_part(path, ranged: bool = False) -> pq.ParquetFile:
    """A part's ParquetFile, format-checked: local, ranged reads for a URL, whole in memory for http
    unless `ranged` (which needs fsspec's http)."""
    try:
        if not storage.is_url(path):
            pf = pq.ParquetFile(str(storage.local_path(path)))
        elif storage.is_http(path) and not ranged:
            with storage.open_stream(path) as f:
                pf = pq.ParquetFile(io.BytesIO(f.read()))
        else:
            pf = pq.ParquetFile(storage.open_read(path))
    except (OSError, pa.ArrowException) as e:
        raise DatagenError(f"{path}: unreadable Parquet: {e}") from e
    manifest.check_table_version(path, pf.schema_arrow.empty_table(), kind=PAIRS_KIND)
    return pf


def read_pairs(data_dir, *, columns: Sequence[str] | None = None, required: Sequence[str] = (),
               doc: Mapping | None = None) -> pa.Table:
    """All of DIR/pairs.parquet as one table (its parts in order), each part format-checked; refuses a
    part that lacks a `required` column (or, with `columns`, one of those)."""
    tables = []
    for path in part_paths(data_dir, doc):
        pf = open_part(path)
        missing = [c for c in (*required, *(columns or ())) if c not in pf.schema_arrow.names]
        if missing:
            raise DatagenError(f"{path}: missing column(s) {', '.join(dict.fromkeys(missing))}")
        try:
            tables.append(pf.read(columns=None if columns is None else list(columns), use_threads=False))
        except (OSError, pa.ArrowException) as e:
            raise DatagenError(f"{path}: unreadable Parquet: {e}") from e
    try:
        return tables[0] if len(tables) == 1 else pa.concat_tables(tables)
    except pa.ArrowInvalid as e:
        raise DatagenError(f"{storage.join(data_dir, PAIRS_PARQUET)}: its parts have other columns ({e})") from e


def pairs_schema(data_dir, doc: Mapping | None = None) -> pa.Schema:
    """The columns of DIR/pairs.parquet (its first part's footer)."""
    return open_part(part_paths(data_dir, doc)[0]).schema_arrow


def verify_parts(data_dir, doc: Mapping) -> tuple[pa.Table | None, list[tuple[str, str]], list[str]]:
    """DIR/pairs.parquet read whole and checked against dataset.json's record of its parts (each part's
    size, rows and sha256, the folder's sha256, no part missing or unrecorded, nothing else in the
    folder): (the table or None, problems as (where, what), warnings)."""
    path = storage.join(data_dir, PAIRS_PARQUET)
    problems: list[tuple[str, str]] = []
    warnings: list[str] = []
    if single_file(path):
        return None, [(PAIRS_PARQUET, str(_old_layout(path, data_dir)).split(": ", 1)[1])], warnings
    try:
        paths = part_paths(data_dir, doc)
    except DatagenError as e:
        return None, [(PAIRS_PARQUET, str(e).split(": ", 1)[-1])], warnings
    record = ((doc.get("pair") or {}).get("pairs_parquet") or {}) if isinstance(doc.get("pair"), dict) else {}
    recorded = {f"{PAIRS_PARQUET}/{p['path'].rsplit('/', 1)[-1]}": p for p in record.get("parts", [])}
    if record and folder_sha256(record.get("parts", [])) != record.get("sha256"):
        problems.append((PAIRS_PARQUET, "the folder's sha256 differs from the one recorded in dataset.json"))
    if not storage.is_http(path):
        for name in storage.listdir(path, temporary=True):
            rel = f"{PAIRS_PARQUET}/{name}"
            if storage.is_temporary(name):
                warnings.append(f"{rel}: temporary file of an interrupted write (never merged)")
            elif recorded and rel not in recorded:
                problems.append((rel, "extra file: not a part dataset.json records (readers of the folder read it)"))
    tables = []
    for url in paths:
        rel = f"{PAIRS_PARQUET}/{url.rsplit('/', 1)[-1]}"
        if not storage.exists(url):
            problems.append((rel, "missing (dataset.json records it)"))
            continue
        raw = storage.read_bytes(url)
        want = recorded.get(rel)
        if want and (len(raw) != want.get("size") or hashlib.sha256(raw).hexdigest() != want.get("sha256")):
            problems.append((rel, "corrupt: size or sha256 differs from the one recorded in dataset.json"))
        try:
            t = pq.ParquetFile(io.BytesIO(raw)).read(use_threads=False)
            manifest.check_table_version(url, t, kind=PAIRS_KIND)
        except (pa.ArrowException, DatagenError) as e:
            problems.append((rel, f"unreadable: {str(e).split(': ', 1)[-1] if isinstance(e, DatagenError) else e}"))
            continue
        if want and t.num_rows != want.get("rows"):
            problems.append((rel, f"{t.num_rows} rows, dataset.json records {want.get('rows')}"))
        tables.append(t)
    if len(tables) < len(paths):
        return None, problems, warnings
    try:
        return (tables[0] if len(tables) == 1 else pa.concat_tables(tables)), problems, warnings
    except pa.ArrowInvalid as e:
        return None, problems + [(PAIRS_PARQUET, f"its parts have other columns ({e})")], warnings
