"""Manifests: Parquet tables and DIR/dataset.json, written atomically, read with a version check.

Every table datagen writes carries `datagen_format_version` (and the kind of table) in its Parquet
schema metadata; readers refuse a table from another FORMAT_VERSION instead of misreading it.
dataset.json holds one section per stage ("render", "pair", ...) beside the versions; a stage updates
its own section and keeps the others.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from datagen import FORMAT_VERSION, DatagenError, __version__
from datagen.storage import atomic_write, check_relpath, exists, is_http, is_url, read_bytes
from datagen.storage import path as _storage_path
from datagen.shards.layout import DATASET_JSON, VIEW_COLUMNS, VIEWS_KIND, VIEWS_PARQUET

VERSION_KEY = b"datagen_format_version"
REGENERATE = "datagen render --overwrite, then datagen pair"  # version 1 has no checksums to check views by
KIND_KEY = b"datagen_kind"


# --- Parquet ---

def table_bytes(table: pa.Table, *, kind: str, extra: Mapping[str, str] | None = None) -> bytes:
    """Parquet bytes of `table` with the version stamp (same table -> same bytes)."""
    meta = dict(table.schema.metadata or {})
    meta[VERSION_KEY] = str(FORMAT_VERSION).encode()
    meta[KIND_KEY] = kind.encode()
    for k, v in (extra or {}).items():
        meta[k.encode()] = v.encode()
    buf = io.BytesIO()
    pq.write_table(table.replace_schema_metadata(meta), buf, compression="zstd")
    return buf.getvalue()


def write_table(path: str | os.PathLike, table: pa.Table, *, kind: str,
                extra: Mapping[str, str] | None = None) -> None:
    """Write a Parquet manifest atomically, stamped with FORMAT_VERSION and its kind."""
    data = table_bytes(table, kind=kind, extra=extra)
    with atomic_write(path) as f:
        f.write(data)


def read_table(path: str | os.PathLike, *, kind: str | None = None,
               columns: list[str] | None = None, required: list[str] | None = None) -> pa.Table:
    """Read a manifest; refuse another format version, another kind, or missing columns."""
    if not exists(path):
        raise DatagenError(f"{path}: does not exist")
    try:
        table = pq.ParquetFile(io.BytesIO(read_bytes(path)) if is_url(path) else path).read(columns=columns, use_threads=False)
        # (pq.read_table imports pyarrow.dataset: slow; pyarrow 26's reader threads can abort the
        # process at exit, 'terminate called without an active exception', ~2% of runs)
    except (pa.ArrowException, OSError) as e:
        raise DatagenError(f"{path}: unreadable Parquet: {e}") from e
    check_table_version(path, table, kind=kind)
    missing = [c for c in (required or []) if c not in table.column_names]
    if missing:
        raise DatagenError(f"{path}: missing column(s) {', '.join(missing)}")
    return table


def check_table_version(path: str | os.PathLike, table: pa.Table, *, kind: str | None = None) -> None:
    meta = table.schema.metadata or {}
    version = meta.get(VERSION_KEY)
    if version is None:
        raise DatagenError(f"{path}: not a datagen manifest (no {VERSION_KEY.decode()} in its metadata)")
    if version.decode() != str(FORMAT_VERSION):
        raise DatagenError(f"{path}: written by format version {version.decode()}, "
                           f"this datagen reads version {FORMAT_VERSION}; regenerate it ({REGENERATE})")
    if kind is not None and meta.get(KIND_KEY, b"").decode() != kind:
        raise DatagenError(f"{path}: holds a {meta.get(KIND_KEY, b'?').decode()!s} table, expected {kind}")


def table_metadata(path: str | os.PathLike) -> dict[str, str]:
    """The schema metadata of a Parquet file (cheap: reads the footer only); {} if unreadable."""
    try:
        meta = pq.read_schema(io.BytesIO(read_bytes(path)) if is_url(path) else path).metadata or {}
    except (pa.ArrowException, OSError, DatagenError):
        return {}
    return {k.decode(): v.decode() for k, v in meta.items()}


# --- JSON ---

def _clean(obj: Any) -> Any:
    """JSON-safe copy: NaN/inf become null (JSON has no NaN), tuples become lists."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalars
        return _clean(obj.item())
    return obj


def json_bytes(obj: Any, *, indent: int | None = None) -> bytes:
    """Deterministic JSON bytes (key order as given, NaN as null)."""
    sep = (",", ": ") if indent else (",", ":")
    return json.dumps(_clean(obj), indent=indent, separators=sep, ensure_ascii=False,
                      allow_nan=False).encode("utf-8")


def write_json(path: str | os.PathLike, obj: Any) -> None:
    with atomic_write(path) as f:
        f.write(json_bytes(obj, indent=2) + b"\n")


def read_json(path: str | os.PathLike, data: bytes | None = None) -> Any:
    try:
        return json.loads(read_bytes(path) if data is None else data)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatagenError(f"{path}: not valid JSON: {e}") from e
    except RecursionError:
        raise DatagenError(f"{path}: not a datagen JSON file (nested too deep)") from None


def _read_if_there(path) -> bytes | None:
    """The file's bytes, or None when there is none (http(s) too: 404, without fsspec)."""
    if is_http(path):
        import urllib.error
        import urllib.request
        try:
            with urllib.request.urlopen(os.fspath(path), timeout=60) as r:
                return r.read()
        except urllib.error.HTTPError as e:
            if e.code == 404:
                return None
            raise DatagenError(f"{path}: cannot read: HTTP {e.code}") from e
        except OSError as e:
            raise DatagenError(f"{path}: cannot read: {e}") from e
    return read_bytes(path) if exists(path) else None


# --- dataset.json ---

def dataset_path(data_dir: str | os.PathLike) -> Path:
    return _storage_path(data_dir) / DATASET_JSON


def read_dataset(data_dir: str | os.PathLike, *, required: str | None = None) -> dict:
    """DIR/dataset.json, version-checked; {} when absent (unless `required` names a section)."""
    path = dataset_path(data_dir)
    data = _read_if_there(path)
    if data is None:
        if required:
            raise DatagenError(f"{path}: does not exist (run `datagen {required}` first)")
        return {}
    doc = read_json(path, data)
    if not isinstance(doc, dict):
        raise DatagenError(f"{path}: not a datagen dataset.json")
    version = doc.get("format_version")
    if version != FORMAT_VERSION:
        raise DatagenError(f"{path}: written by format version {version}, "
                           f"this datagen reads version {FORMAT_VERSION}; regenerate it ({REGENERATE})")
    if required and not isinstance(doc.get(required), dict):
        raise DatagenError(f"{path}: has no '{required}' section (run `datagen {required}` first)")
    return doc


def unfinished_stage(doc: Mapping[str, Any], stage: str) -> str | None:
    """Why `stage` ("render", "pair") of a dataset.json document did not finish; None if it did.

    A stage that writes its section only when done (render) is finished when the section is
    there; one that marks its plan first (pair: status "writing") is finished at "complete".
    """
    section = doc.get(stage)
    if not isinstance(section, dict):
        return f"the {stage} stage did not finish (no '{stage}' section); rerun `datagen {stage}`"
    status = section.get("status", "complete")
    if status != "complete":
        return f"the {stage} stage did not finish (status {status!r}); rerun `datagen {stage}`"
    return None


def update_dataset(data_dir: str | os.PathLike, section: str, content: Mapping[str, Any],
                   *, drop: tuple[str, ...] = ()) -> dict:
    """Set one stage's section of dataset.json (other sections kept, `drop` ones removed)."""
    doc = read_dataset(data_dir)
    out = {"format_version": FORMAT_VERSION, "datagen_version": __version__}
    for k, v in doc.items():
        if k not in out and k != section and k not in drop:
            out[k] = v
    out[section] = dict(content)
    write_json(dataset_path(data_dir), out)
    return out


def param_differences(old: Mapping[str, Any], new: Mapping[str, Any],
                      defaults: Mapping[str, Any] | None = None) -> list[str]:
    """'key: old -> new' for every key whose value differs (JSON-normalised); a key absent from one
    side takes its value from `defaults` (what a stage does not record)."""
    old_c, new_c = _clean({**(defaults or {}), **old}), _clean({**(defaults or {}), **new})
    diffs = []
    for k in sorted(set(old_c) | set(new_c)):
        if old_c.get(k) != new_c.get(k):
            diffs.append(f"{k}: {old_c.get(k)!r} -> {new_c.get(k)!r}")
    return diffs


def run_token(params: Mapping[str, Any], ignore: tuple[str, ...] = ()) -> str:
    """A stage run's token: derived from everything that fixes its samples (its params, which hold
    the seed and the sha256 of its input, except `ignore`), so runs that write the same samples share
    it and a re-run with other data does not. Recorded in dataset.json and in every row and sample."""
    return hashlib.sha256(json_bytes({k: v for k, v in params.items() if k not in ignore})).hexdigest()[:16]


def check_finished(data_dir: str | os.PathLike, stage: str, *, what: str) -> dict:
    """dataset.json when its `stage` finished (or {} when there is no dataset.json: nothing recorded
    to check against), else a DatagenError: `what` must not read an unfinished stage's outputs."""
    doc = read_dataset(data_dir)
    if doc:
        why = unfinished_stage(doc, stage)
        if why:
            raise DatagenError(f"{dataset_path(data_dir)}: {why}; {what} reads only a finished one")
    return doc


# --- the views manifest, as the pair stage and the tools read it ---

def read_views(data_dir: str | os.PathLike) -> dict[str, np.ndarray]:
    """DIR/views.parquet as column arrays, version-checked and validated."""
    path = _storage_path(data_dir) / VIEWS_PARQUET
    if not path.exists():
        raise DatagenError(f"{path}: does not exist (run `datagen render` first)")
    read_dataset(data_dir)  # version check of dataset.json when present
    table = read_table(path, kind=VIEWS_KIND, required=list(VIEW_COLUMNS))
    for name in ("shard", "offset", "size", "crc32"):  # where each JPEG is, and what it must be
        if table.column(name).null_count:
            raise DatagenError(f"{path}: {table.column(name).null_count} view(s) have no {name}; rerun datagen render")
    views = {}
    for name in table.column_names:
        if name == "rotation":
            continue
        col = table.column(name)
        if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            import pyarrow.compute as pc  # here only: importing it costs ~0.1 s of every command's start
            views[name] = pc.fill_null(col, "").to_numpy(zero_copy_only=False).astype(str)
        else:
            views[name] = col.to_numpy(zero_copy_only=False)
    check_view_columns(path, views)
    for rel in np.unique(views["shard"]):
        check_relpath(str(rel), "view shard", str(path))
    return views


def check_view_columns(path, cols: dict) -> None:
    """Headings in [-360, 360] and finite view angles, naming the first bad panorama or view."""
    heading = np.asarray(cols["heading_deg"], float)
    bad = ~np.isfinite(heading) | (np.abs(heading) > 360.0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DatagenError(f"{path}: heading_deg {heading[i]} of panorama {str(cols['pano_id'][i])!r} "
                           "is outside [-360, 360]")
    for name in ("yaw_deg", "pitch_deg", "roll_deg", "world_yaw_deg"):
        v = np.asarray(cols[name], float)
        if not np.isfinite(v).all():
            i = int(np.flatnonzero(~np.isfinite(v))[0])
            raise DatagenError(f"{path}: {name} of view {str(cols['view_id'][i])!r} is not a number")
