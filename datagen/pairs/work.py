"""The pair stage's work files: Arrow IPC, lz4, written atomically, in DIR/pairs.work/pair-<key>/.

DIR/pairs.work may be a folder, or a link to (or a mount of) a folder on a scratch disk that
other datasets may share: a run writes and deletes only inside its own folder there, named after
DIR's real path (`work_folder`), and never follows a link it finds inside it.

A work file is complete when it exists (written atomically), and it is this run's only if its
stamp (schema metadata: its kind and the sha256 of the plan.json it was written under) matches:
a resumed run skips a unit whose file is complete and this plan's, and redoes any other (another
plan's, another kind's, unreadable). A unit's result rides on an empty last batch, written once
known: JSON, and its numpy arrays (a draw's stratum counts) as lz4 bytes beside it (as JSON they
took a unit ~10 ms each way, ~0.3 s of a small stage); a draw file's schema metadata holds where
each fine key range's batches are. Readers and
writers use no threads: a unit has its core, and buffers freed by other threads stay in those
threads' arenas (a draw unit held ~10 MiB more with them).
"""
from __future__ import annotations

import contextlib
import functools
import gc
import hashlib
import json
import multiprocessing
import os

import numpy as np
import pyarrow as pa

from datagen import DatagenError, storage
from datagen.pairs.labels import CANDIDATE_COLUMNS, COMPACT
from datagen.shards.pairs import empty_batch

# The pair stage's worker processes take the system allocator: with pyarrow's default (mimalloc)
# a draw unit held ~45 MiB more, and more after each unit it ran. Two glibc arenas: each thread's
# own arena reserves 64 MiB of address space, which RLIMIT_AS counts (the memory-limit test failed
# without it). Either can be overridden from the environment.
UNIT_ENV = {"ARROW_DEFAULT_MEMORY_POOL": "system", "MALLOC_ARENA_MAX": "2"}


@contextlib.contextmanager
def unit_environment():
    """UNIT_ENV (where not set) for the processes started inside, restored after: the pair
    stage's workers only, not other stages' processes started later."""
    added = {k: v for k, v in UNIT_ENV.items() if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)

WORK_DIR = "pairs.work"
FILE_KINDS = {"cells": "part", "buckets": "unit", "runs": "bucket"}  # work file kinds (folders): name prefix
PLAN = "plan.json"
STAMP_KEY = b"datagen_work"  # a work file's schema metadata: {"kind": ..., "plan": sha256 of plan.json}
RUN_BATCH = 4096  # rows a batch of the runs (shuffle's output)


def work_folder(data_dir) -> str:
    """DIR's own work folder: DIR/pairs.work/pair-<16 hex digits of the sha256 of DIR's real path
    (or URL)>, so that datasets whose pairs.work links to one scratch folder never share one."""
    key = os.fspath(data_dir) if storage.is_url(data_dir) else os.path.realpath(storage.local_path(data_dir))
    return storage.join(data_dir, WORK_DIR, "pair-" + hashlib.sha256(key.encode("utf-8")).hexdigest()[:16])


def work_path(data_dir, kind: str, i: int) -> str:
    return storage.join(work_folder(data_dir), kind, f"{FILE_KINDS[kind]}-{i:06d}.arrow")


def open_work_folder(data_dir) -> str:
    """DIR's work folder, after checking where it lies: DIR/pairs.work missing, a folder, or a link
    to one (kept as it is); no link (which datagen never makes) in its own folder."""
    folder = work_folder(data_dir)
    if storage.is_url(data_dir):
        return folder
    top = storage.local_path(storage.join(data_dir, WORK_DIR))
    if top.is_symlink() and not top.is_dir():
        raise DatagenError(f"{top}: a link to {os.readlink(top)}, which is not a folder "
                           "(pairs.work may link to a folder, e.g. on a scratch disk)")
    if top.exists() and not top.is_dir():
        raise DatagenError(f"{top}: exists and is not a folder")
    storage.refuse_link(folder, *(storage.join(folder, k) for k in FILE_KINDS))
    return folder


def remove_work_folder(data_dir) -> None:
    """Delete DIR's work folder (never through a link), then DIR/pairs.work itself if it is an
    empty folder (a link, a mount point or a folder holding anything else stays)."""
    storage.remove_tree(work_folder(data_dir))
    top = storage.join(data_dir, WORK_DIR)
    if not storage.is_url(top) and not storage.local_path(top).is_symlink():
        with contextlib.suppress(OSError):
            os.rmdir(storage.local_path(top))


def plan_stamp(work) -> str:
    """The sha256 of a work folder's plan.json, as its work files carry it."""
    return hashlib.sha256(storage.read_bytes(storage.join(work, PLAN))).hexdigest()


def _stamp_of(path) -> bytes:
    """What a work file written now carries: its kind (its folder) and its folder's plan."""
    kinds = os.path.dirname(os.fspath(path))
    return json.dumps({"kind": os.path.basename(kinds), "plan": plan_stamp(os.path.dirname(kinds))}).encode()


def complete(path, plan: str) -> bool:
    """A work file of this plan and of the kind its name says is there: its unit is done. A missing,
    unreadable or foreign one (no stamp, another plan's or another kind's) is redone."""
    if not storage.exists(path):
        return False
    try:
        stamp = json.loads(open_batches(path).schema.metadata[STAMP_KEY])
    except (DatagenError, KeyError, TypeError, ValueError):
        return False
    return stamp == {"kind": os.path.basename(os.path.dirname(os.fspath(path))), "plan": plan}


def write_batches(path, schema: pa.Schema, batches, result=None) -> None:
    """Batches into one IPC file; `result` (a dict, or a function giving it once the batches are
    written) on an empty last batch. The file's stamp goes into the schema metadata."""
    schema = schema.with_metadata({**(schema.metadata or {}), STAMP_KEY: _stamp_of(path)})
    with storage.atomic_write(path) as f:
        with pa.ipc.new_file(f, schema, options=pa.ipc.IpcWriteOptions(compression="lz4", use_threads=False)) as w:
            for b in batches:
                w.write_batch(b)
            if result is not None:
                doc = result() if callable(result) else result
                w.write_batch(empty_batch(schema), custom_metadata=_result_metadata(doc))


RESULT_DTYPES = ("<i8",)  # what a result's arrays may hold (a read refuses any other)


def _result_metadata(doc: dict) -> dict:
    """A unit result as custom metadata: b"result" (JSON; its arrays named under "_arrays" with dtype
    and shape) and each array's lz4 bytes under b"array:<name>"."""
    plain, arrays, meta = {}, {}, {}
    for k, v in doc.items():
        if isinstance(v, np.ndarray):
            a = np.ascontiguousarray(v, np.dtype(RESULT_DTYPES[0]))
            arrays[k] = [a.dtype.str, list(a.shape), hashlib.sha256(a).hexdigest()]
            meta[f"array:{k}"] = pa.compress(a, "lz4", asbytes=True)
        else:
            plain[k] = v
    meta["result"] = json.dumps({**plain, "_arrays": arrays})
    return meta


def _result_of(meta) -> dict:
    doc = json.loads(meta[b"result"])
    for k, (dtype, shape, digest) in doc.pop("_arrays", {}).items():
        if dtype not in RESULT_DTYPES or not all(isinstance(n, int) and n >= 0 for n in shape):
            raise ValueError(f"array {k!r} of dtype {dtype!r}, shape {shape!r}")
        size = int(np.prod(shape)) * np.dtype(dtype).itemsize
        raw = pa.decompress(meta[f"array:{k}".encode()], size, "lz4", asbytes=True)
        # the codec fills a buffer of the size asked, whatever its input held: the digest says
        if len(raw) != size or hashlib.sha256(raw).hexdigest() != digest:
            raise ValueError(f"array {k!r}: its bytes do not match the shape {shape} and sha256 recorded")
        doc[k] = np.frombuffer(raw, dtype).reshape(shape)
    return doc


def open_batches(path, columns=None, mapped: bool = True) -> pa.ipc.RecordBatchFileReader:
    """A work file's reader (memory-mapped on disk, else read as asked); with `columns`, its batches
    hold only those. No threads: a unit has its core, and buffers freed by other threads stay in
    their arenas."""
    try:
        if storage.is_url(path):
            src = pa.PythonFile(storage.open_read(path), mode="r")
        else:
            src = pa.memory_map(str(path)) if mapped else pa.OSFile(str(path))
        if columns is None:
            return pa.ipc.open_file(src, options=pa.ipc.IpcReadOptions(use_threads=False))
        names = CANDIDATE_COLUMNS if columns is COMPACT else open_batches(path).schema.names  # draw files: known
        fields = [names.index(c) for c in columns]
        r = pa.ipc.open_file(src, options=pa.ipc.IpcReadOptions(use_threads=False, included_fields=fields))
        if tuple(r.schema.names) != tuple(names[i] for i in sorted(fields)):
            raise DatagenError(f"{path}: columns {r.schema.names} where {list(columns)} were expected")
        return r
    except (pa.ArrowException, OSError) as e:
        if isinstance(e, MemoryError) or "Cannot allocate memory" in str(e):  # the process, not the file
            raise DatagenError(f"{path}: out of memory while mapping this work file ({e}); give the stage more "
                               "memory or fewer --workers and rerun: the finished work files are kept") from e
        raise DatagenError(f"{path}: unreadable work file ({e}); remove {WORK_DIR}/ and rerun") from e


def unit_result(path, reader=None) -> dict:
    r = open_batches(path) if reader is None else reader
    try:
        _, meta = r.get_batch_with_custom_metadata(r.num_record_batches - 1)
        return _result_of(meta)
    except (pa.ArrowException, OSError, KeyError, IndexError, TypeError, ValueError) as e:
        raise DatagenError(f"{path}: work file without its result ({e}); remove {WORK_DIR}/ and rerun") from e


def fresh_unit_memory() -> None:
    """In a worker process, at a unit's start: hand what earlier units freed back to the system
    (glibc's malloc_trim; a worker runs every wave's units, and without it the heap they freed stayed
    in its RSS: +40 MiB a unit at 100K panoramas), then start the peak RSS afresh (Linux:
    clear_refs 5), so that a unit's peak is its own. Where either is missing, nothing changes but the
    figure (an upper bound). The driver's (units run in process) is left whole: it is what the run
    as a whole held. The figure is for benchmarks only."""
    if multiprocessing.parent_process() is None:
        return
    gc.collect()  # (cycles holding an earlier unit's buffers or mapped files)
    _malloc_trim()
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


@functools.cache
def _libc():
    import ctypes
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc
        return None


def _malloc_trim() -> None:
    trim = getattr(_libc(), "malloc_trim", None)
    if trim is not None:
        trim(0)


def peak_rss() -> int:
    """This process's peak RSS in bytes (VmHWM; 0 where /proc is missing): for benchmarks only."""
    try:
        with open("/proc/self/status") as f:
            return next((int(ln.split()[1]) * 1024 for ln in f if ln.startswith("VmHWM:")), 0)
    except OSError:
        return 0


def one_chunk(batches: list) -> pa.Table:
    """The batches as a table of one chunk a column (numpy views and takes of it copy nothing
    and are fast), combined a column at a time so that the two copies never all exist."""
    table = pa.Table.from_batches(batches)
    batches.clear()
    columns = {}
    for name in table.column_names:
        columns[name] = table.column(name).combine_chunks()
        table = table.drop_columns([name])
    return pa.table(columns)


class Runs:
    """Pieces of rows in order -> record batches of exactly RUN_BATCH rows (the last one fewer)."""

    def __init__(self):
        self.pending: pa.Table | None = None

    def add(self, piece: pa.Table):
        t = piece if self.pending is None else pa.concat_tables([self.pending, piece])
        while t.num_rows >= RUN_BATCH:
            yield t.slice(0, RUN_BATCH).combine_chunks().to_batches()[0]
            t = t.slice(RUN_BATCH)
        self.pending = t.combine_chunks()  # a copy: a slice would hold the whole piece

    def flush(self):
        if self.pending is not None and self.pending.num_rows:
            yield self.pending.combine_chunks().to_batches()[0]
        self.pending = None


MAX_READERS = 512  # a shuffle keeps up to this many units' files open (read, not mapped: no RSS)


class Readers:
    """The units' draw files, each opened once (its footer parsed once) where there are few enough."""

    def __init__(self, data_dir, n_units: int):
        self.paths = [work_path(data_dir, "buckets", u) for u in range(n_units)]
        self.open: dict = {}

    def __call__(self, u: int) -> pa.ipc.RecordBatchFileReader:
        r = self.open.get(u)
        if r is None:
            r = open_batches(self.paths[u], mapped=False)
            if len(self.paths) <= MAX_READERS:
                self.open[u] = r
        return r
