"""Streaming loader over pair shards (webdataset tars), exact across ranks and DataLoader workers.

Each epoch is a pure function of (seed, epoch): the shard order is shuffled, the shards' samples are
laid end to end, and every (rank, worker) gets one contiguous range of that sequence, sized in
whole batches. So no sample is read twice, none is missed (except the documented ragged remainder)
and every rank yields exactly `len(loader)` batches. Each worker runs a webdataset pipeline

    ranges -> read_ranges (tar members, still encoded) -> shuffled (seeded buffer)
           -> decoded (cv2: DCT-scaled decode, INTER_AREA resize)
           -> batched (planar RGB, normalised float32, written into a shared-memory slot)

and the main process hands the slot out as the batch's tensor without a copy (for a CUDA device
the slot holds uint8, normalised on the GPU). The shuffle buffer's output order is computed up
front from its seed, so a resumed job knows which samples it already consumed and drops them
before decoding.

Ragged policy: "drop" gives each rank floor(N / (world_size * batch_size)) full batches and leaves
out the tail of the epoch's (shuffled) order; "pad" gives ceil(...) batches and fills the last ones
with samples from the start of the epoch's order. A corrupt or truncated shard is skipped with a
warning and its lost samples are replaced by repeats of the reader's last good sample, whatever
`ragged` says: dropping them would need the ranks to agree, and every rank must stay at
`len(loader)` batches.
"""
from __future__ import annotations

import io
import json
import logging
import os
import random
import re
import sys
import warnings
import weakref
from dataclasses import dataclass
from typing import Any, Iterable, Iterator, Mapping, Sequence
from urllib.parse import urlparse

import cv2
import numpy as np
import torch
import webdataset as wds

from datagen import DatagenError, seeding
from datagen.shards.layout import PAIR_MEMBERS
from datagen.shards.manifest import check_table_version
from datagen.shards.tar import TarError, split_name, tar_members, tar_samples
from datagen.sources.panorama import jpeg_size

log = logging.getLogger(__name__)

REQUIRED = PAIR_MEMBERS
OVERLAP = {"large": 0, "small": 1, "none": 2}
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
RAGGED = ("drop", "pad")


# --- opening shards and manifests ---

def _is_local(url: str) -> bool:
    scheme = urlparse(url).scheme
    return scheme in ("", "file") or len(scheme) == 1  # a Windows drive letter is not a scheme


def open_url(url: str):
    """A binary reader for a local path, http(s) (webdataset's gopen) or any fsspec URL (s3://...)."""
    scheme = urlparse(url).scheme
    if _is_local(url):  # a large buffer: members are read one by one, most smaller than 1 MiB
        return open(urlparse(url).path if scheme == "file" else url, "rb", buffering=1 << 20)
    if scheme in ("http", "https"):
        return wds.gopen(url, "rb")
    try:
        import fsspec
    except ImportError as e:
        raise DatagenError(f"{url}: reading {scheme}:// needs fsspec (pip install 'datagen[s3]')") from e
    return fsspec.open(url, "rb").open()


def _join(base: str, rel: str) -> str:
    return os.path.join(base, rel) if _is_local(base) else base.rstrip("/") + "/" + rel


@dataclass(frozen=True)
class Shard:
    url: str
    count: int  # samples


def folder_shards(folder: str, split: str) -> list[Shard]:
    """The shards of `split` and their sample counts, from DIR/pairs.parquet."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = _join(folder, "pairs.parquet")
    try:
        with open_url(path) as f:
            table = pq.read_table(io.BytesIO(f.read()), columns=["split", "shard", "index"])
    except (OSError, pa.ArrowException, KeyError) as e:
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
        out.append(Shard(_join(folder, sh), len(idx)))
    return out


def expand_urls(source: str | Sequence[str]) -> list[str]:
    """Shard URLs from a brace pattern ("pairs/train-{000000..000009}.tar") or a list of them."""
    import braceexpand

    items = [source] if isinstance(source, (str, os.PathLike)) else list(source)
    return [u for item in items for u in braceexpand.braceexpand(os.fspath(item))]


def complete(parts: Mapping[str, bytes]) -> bool:
    return all(p in parts for p in REQUIRED)


def _lacks(parts) -> str:
    return ", ".join(p for p in REQUIRED if p not in parts)


def scan_shard(url: str) -> tuple[int, str | None]:
    """(complete samples, problem or None) from a header walk (data is seeked over where it can be)."""
    n, key, exts = 0, None, set()
    try:
        with open_url(url) as f:
            for m in tar_members(f):
                k, ext = split_name(m.name) if m.is_file else (None, None)
                if k is None:
                    continue
                if k != key:
                    if key is not None:
                        if not complete(exts):
                            return n, f"sample {key} lacks {_lacks(exts)}"
                        n += 1
                    key, exts = k, set()
                exts.add(ext.lower())
    except (OSError, TarError, ValueError) as e:
        return n, f"{type(e).__name__}: {e}"
    if key is not None:
        if not complete(exts):
            return n, f"sample {key} lacks {_lacks(exts)}"
        n += 1
    return n, None


# --- the epoch plan (pure functions) ---

def shard_order(n: int, seed: int, epoch: int, shuffle: bool) -> list[int]:
    order = list(range(n))
    if shuffle:
        seeding.py_random(seed, epoch, 0).shuffle(order)
    return order


def batches_per_rank(total: int, world_size: int, batch_size: int, ragged: str) -> int:
    per = world_size * batch_size
    return total // per if ragged == "drop" else -(-total // per)


def worker_range(nb: int, rank: int, worker: int, num_workers: int, batch_size: int) -> tuple[int, int, int]:
    """(first, stop) positions in the epoch sequence and the batch count of one (rank, worker).

    Worker w makes the rank's batches w, w+W, ...: the order a torch DataLoader collects them in.
    """
    counts = [len(range(w, nb, num_workers)) for w in range(num_workers)]
    first = (rank * nb + sum(counts[:worker])) * batch_size
    return first, first + counts[worker] * batch_size, counts[worker]


def segments(counts: Sequence[int], order: Sequence[int], first: int, stop: int) -> list[tuple[int, int, int]]:
    """(shard, start, stop) pieces covering positions first..stop-1 of the shards laid end to end in
    `order`; positions past the end wrap to the start (the "pad" policy)."""
    total = sum(counts)
    bounds, pos = [], 0
    for i in order:
        if counts[i]:
            bounds.append((pos, i))
            pos += counts[i]
    out = []
    p = first
    while p < stop:
        q = p % total
        base, i = next((b, i) for b, i in reversed(bounds) if b <= q)
        take = min(counts[i] - (q - base), stop - p)
        out.append((i, q - base, q - base + take))
        p += take
    return out


def buffer_order(n: int, bufsize: int, rng: random.Random, initial: int = 100) -> list[int]:
    """The order (arrival indices) a shuffle buffer of `bufsize` emits n items in.

    Like webdataset's shuffle: output starts once `initial` items are in, and the buffer grows by
    one per output until full, so the first batch does not wait for a full buffer to be read."""
    initial = min(initial, bufsize)
    buf, out, i = [], [], 0
    while i < n:
        buf.append(i)
        i += 1
        if len(buf) < bufsize and i < n:
            buf.append(i)
            i += 1
        if len(buf) >= initial:
            j = rng.randrange(len(buf))
            buf[j], buf[-1] = buf[-1], buf[j]
            out.append(buf.pop())
    rng.shuffle(buf)
    return out + buf


# --- worker stages ---

class Counters:
    """Per-worker counts and warnings, handed to the main process with the next batch."""

    def __init__(self):
        self.counts: dict[str, int] = {}
        self.events: list[tuple[str, str]] = []  # (shard url or "", message)

    def add(self, name: str, n: int = 1) -> None:
        self.counts[name] = self.counts.get(name, 0) + n

    def take(self) -> dict:
        out = {"counts": self.counts, "events": self.events}
        self.counts, self.events = {}, []
        return out


def read_ranges(pieces: Iterable[tuple[str, int, int]], counters: Counters,
                fallback: Sequence[str] = ()) -> Iterator[tuple[str, dict]]:
    """Exactly sum(stop - start) samples: lost ones (corrupt shard) become repeats of a good one."""
    last, pending = None, 0
    for url, start, stop in pieces:
        good, problem = 0, None
        try:
            with open_url(url) as f:
                for key, parts in tar_samples(f, start, stop):
                    if not complete(parts):
                        problem = f"sample {key} lacks {_lacks(parts)}"
                        continue
                    good += 1
                    last = (key, parts)
                    yield last
                    for _ in range(pending):
                        counters.add("padded_samples")
                        yield last
                    pending = 0
        except Exception as e:  # any unreadable shard: skip, count, keep the batch count
            problem = f"{type(e).__name__}: {e}"
        lost = (stop - start) - good
        if lost:
            problem = problem or "truncated"
            counters.add("skipped_samples", lost)
            counters.events.append((url, f"{url}: corrupt shard ({problem}): {lost} sample(s) of "
                                         f"{start}..{stop - 1} skipped, replaced by repeats"))
            if last is None:
                pending += lost
                continue
            for _ in range(lost):
                counters.add("padded_samples")
                yield last
    if pending:
        for url in fallback:  # nothing readable in this worker's range: borrow one sample
            try:
                with open_url(url) as f:
                    last = next((s for s in tar_samples(f) if complete(s[1])), None)
            except Exception:
                last = None
            if last is not None:
                break
        if last is None:
            raise DatagenError("no readable sample in any shard")
        for _ in range(pending):
            counters.add("padded_samples")
            yield last


def shuffled(items: Iterable[Any], order: Sequence[int], skip: int = 0) -> Iterator[Any]:
    """Items in `order` (arrival indices, from buffer_order), minus the first `skip` outputs, which are
    dropped as they arrive; holds about as many items as the buffer it replays."""
    need = order[skip:]
    dropped = np.zeros(len(order), bool)
    dropped[list(order[:skip])] = True
    held: dict[int, Any] = {}
    j = i = 0
    for i, item in enumerate(items, 1):
        if not dropped[i - 1]:
            held[i - 1] = item
        while j < len(need) and need[j] in held:
            yield held.pop(need[j])
            j += 1
    if j != len(need):
        raise RuntimeError(f"shuffle got {i} items, expected {len(order)}")


_REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}
def dct_factor(height: int, width: int, size: int) -> int:
    """The largest libjpeg scale-down (1, 2, 4, 8) that still gives at least size x size pixels."""
    for k in (8, 4, 2):
        if -(-height // k) >= size and -(-width // k) >= size:
            return k
    return 1


def decode_image(data: bytes, size: int, dct: bool = True) -> np.ndarray:
    """JPEG bytes -> BGR uint8 (size, size, 3) (RGB comes with the planes).

    With `dct`, libjpeg decodes at 1/2, 1/4 or 1/8 scale (DCT scaling, as PIL's draft mode) when the
    image is at least that many times `size`: a 256 crop for 128 decodes ~25 % faster and needs no
    resize. What is left over is resized with INTER_AREA, which is all that happens without `dct`."""
    k = 1
    if dct:
        hw = jpeg_size(data)
        k = dct_factor(*hw, size) if hw else 1
    img = cv2.imdecode(np.frombuffer(data, np.uint8), _REDUCED[k] if k > 1 else cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a decodable image")
    if img.shape[0] != size or img.shape[1] != size:
        img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    return img


LABELS = ("rel_yaw_bin", "pitch1_bin", "pitch2_bin", "overlap", "rotation")
_LABEL_RE = re.compile(rb'"(' + "|".join(LABELS).encode() + rb')"\s*:\s*("[^"\\]*"|\[[^\]]*\]|-?\d+)\s*[,}]')


def pair_labels(data: bytes) -> dict:
    """The batch's fields from a sample's JSON: found by one regex over the bytes, the rest left
    unparsed (json.loads of the whole ~900 bytes `datagen pair` writes costs 4x more). Anything the
    regex does not take plainly (floats for bins, escapes, a field missing) goes through json.loads."""
    found = dict(_LABEL_RE.findall(data))
    try:
        if len(found) == len(LABELS):
            rot = found[b"rotation"]
            return {"rel_yaw_bin": int(found[b"rel_yaw_bin"]), "pitch1_bin": int(found[b"pitch1_bin"]),
                    "pitch2_bin": int(found[b"pitch2_bin"]), "overlap": OVERLAP[found[b"overlap"][1:-1].decode()],
                    "rotation": [float(x) for x in rot[1:-1].split(b",")] if rot != b"[]" else []}
    except (KeyError, ValueError):
        pass
    meta = json.loads(data)
    return {"rel_yaw_bin": int(meta["rel_yaw_bin"]), "pitch1_bin": int(meta["pitch1_bin"]),
            "pitch2_bin": int(meta["pitch2_bin"]), "overlap": OVERLAP[meta["overlap"]],
            "rotation": [float(x) for x in meta["rotation"]]}


def decode_pair(key: str, parts: Mapping[str, bytes], size: int, dct: bool = True) -> dict:
    return {
        **pair_labels(parts["json"]),
        "img1": decode_image(parts["img1.jpg"], size, dct),
        "img2": decode_image(parts["img2.jpg"], size, dct),
        "pair_id": key,
    }


def decoded(samples: Iterable[tuple[str, dict]], size: int, counters: Counters, dct: bool = True) -> Iterator[dict]:
    """Decoded samples; one that fails to decode is replaced by the previous good one (counted)."""
    last, pending = None, 0
    for key, parts in samples:
        try:
            out = decode_pair(key, parts, size, dct)
        except Exception as e:
            counters.add("skipped_samples")
            counters.add("padded_samples")
            counters.events.append(("", f"sample {key}: undecodable ({type(e).__name__}: {e}), replaced"))
            if last is None:
                pending += 1
            else:
                yield last
            continue
        last = out
        yield out
        for _ in range(pending):
            yield out
        pending = 0
    if pending:
        raise DatagenError("no decodable sample in this worker's range")


def blob_params(dtype, normalize: bool = True):
    """cv2 settings that turn BGR uint8 images into planar RGB `dtype`: uint8 as they are, float32
    ImageNet-normalised ((x/255 - mean) / std), or in [0, 1] when not `normalize`."""
    p = cv2.dnn.Image2BlobParams()
    p.swapRB = True
    if np.dtype(dtype) == np.uint8:
        p.ddepth = cv2.CV_8U
    else:
        p.ddepth = cv2.CV_32F
        std, mean = (IMAGENET_STD, IMAGENET_MEAN) if normalize else (np.ones(3), np.zeros(3))
        p.scalefactor = (*(1 / (255 * std)).tolist(), 0.0)
        p.mean = (*(255 * mean).tolist(), 0.0)  # subtracted before scaling
    return p


def planes(images: Sequence[np.ndarray], out: np.ndarray, params) -> np.ndarray:
    """BGR (S,S,3) images -> `out` (B,3,S,S), RGB, in one cv2 pass straight into `out` (a worker's
    shared-memory slot), so that the main process does no image work at all."""
    res = cv2.dnn.blobFromImagesWithParams(list(images), out, params)
    if res is not out:  # written elsewhere (a binding that could not use `out`): still correct
        out[...] = res
    return out


def planar_rgb(images: Sequence[np.ndarray], out: np.ndarray | None = None) -> np.ndarray:
    """BGR (S,S,3) images -> one uint8 (B,3,S,S) RGB array."""
    h, w = images[0].shape[:2]
    out = np.empty((len(images), 3, h, w), np.uint8) if out is None else out
    return planes(images, out, blob_params(np.uint8))


def collate(samples: list[dict], images: np.ndarray, params) -> dict:
    """A batch as numpy; the images go into `images` (2,B,3,S,S) (a worker's shared-memory slot or a
    pooled array), so the batch itself carries no image bytes."""
    for i, k in enumerate(("img1", "img2")):
        planes([s[k] for s in samples], images[i], params)
    return {
        **{k: np.array([s[k] for s in samples], np.int64) for k in ("rel_yaw_bin", "pitch1_bin", "pitch2_bin")},
        "rotation": np.array([s["rotation"] for s in samples], np.float32).reshape(-1, 3, 3),
        "overlap": np.array([s["overlap"] for s in samples], np.int64),
        "pair_id": [s["pair_id"] for s in samples],
    }


class SlotRing:
    """Shared-memory slots through which workers hand over a batch's images, already in their final
    form (normalised float32, or uint8 for a CUDA device).

    Pickling 8 MB through the DataLoader's pipe, or a fresh shared-memory segment per batch, costs
    about as much as decoding the batch. On the CPU a slot becomes the batch's tensor as it is (no
    copy) and goes back to its worker when that tensor and all its views are gone. A caller that
    keeps many batches would starve the worker, so past `keep` live slots per worker a batch is
    copied out and its slot freed at once. A semaphore per worker counts its free slots and a
    shared flag per slot says which are free."""

    def __init__(self, workers: int, slots: int, shape: tuple[int, ...], dtype=torch.float32, keep: int = 2):
        import multiprocessing

        # keep + the 2 batches a torch DataLoader has in flight per worker (prefetch_factor)
        self.slots, self.keep = max(slots, keep + 2), keep
        self.data = torch.empty((workers, self.slots, *shape), dtype=dtype).share_memory_()
        self.busy = torch.zeros((workers, self.slots), dtype=torch.uint8).share_memory_()
        self.free = [multiprocessing.get_context().Semaphore(self.slots) for _ in range(workers)]
        self.held: list[set[int]] = [set() for _ in range(workers)]  # main process: slots the caller has
        self._np = None

    def __getstate__(self):
        return {**self.__dict__, "_np": None}

    def fits(self, workers: int, shape: tuple[int, ...], dtype) -> bool:
        return tuple(self.data.shape) == (workers, self.slots, *shape) and self.data.dtype == dtype

    def reset(self) -> bool:
        """Ready for a new set of workers (the last ones have exited); False while the caller still
        holds one of its slots (a new ring is needed then). Reusing saves ~25 ms per worker and epoch:
        allocating shared memory and faulting its pages in again."""
        import multiprocessing

        if any(self.held):
            return False
        self.busy.zero_()
        self.free = [multiprocessing.get_context().Semaphore(self.slots) for _ in self.free]
        return True

    def array(self) -> np.ndarray:
        if self._np is None:
            self._np = self.data.numpy()
        return self._np

    def claim(self, worker: int) -> tuple[int, np.ndarray]:
        """(slot, array) for this worker's next batch; waits while all its slots are in use."""
        self.free[worker].acquire()
        busy = self.busy.numpy()[worker]
        j = int(np.flatnonzero(busy == 0)[0])
        busy[j] = 1
        return j, self.array()[worker, j]

    def release(self, worker: int, j: int) -> None:
        self.held[worker].discard(j)
        self.busy.numpy()[worker, j] = 0
        self.free[worker].release()

    def take(self, worker: int, j: int, copy: bool = False) -> torch.Tensor:
        """The slot as a tensor: the shared memory itself, freed when the tensor is gone; a copy
        (and the slot freed now) when `copy` or the caller already holds `keep` of this worker's."""
        if copy or len(self.held[worker]) >= self.keep:
            t = torch.from_numpy(self.array()[worker, j].copy())
            self.release(worker, j)
            return t
        view = self.array()[worker, j]  # an array object of its own: it lives as long as the tensor's storage
        self.held[worker].add(j)
        weakref.finalize(view, self.release, worker, j).atexit = False
        return torch.from_numpy(view)


_SCALE = (1 / (IMAGENET_STD * 255)).reshape(1, 3, 1, 1)
_SHIFT = (-IMAGENET_MEAN / IMAGENET_STD).reshape(1, 3, 1, 1)


class BufferPool:
    """Output arrays reused once nothing else refers to them (a tensor made by torch.from_numpy, or
    any view of it, holds a reference). Fresh 4 MB arrays per batch cost page faults each time
    malloc hands memory back to the system: 3-4x the conversion itself."""

    def __init__(self, size: int = 8):
        self.size, self.arrays = size, []

    def get(self, shape, dtype) -> np.ndarray:
        for a in self.arrays:
            if a.shape == shape and a.dtype == dtype and sys.getrefcount(a) <= 3:  # list, loop var, call
                return a
        a = np.empty(shape, dtype)
        self.arrays = (self.arrays + [a])[-self.size:]
        return a


def normalise(images: np.ndarray, normalize: bool = True, out: np.ndarray | None = None) -> np.ndarray:
    """(B,3,S,S) uint8 RGB -> float32: ImageNet mean/std, or [0, 1] when not normalize.

    One cv2 pass per plane (u8 -> a*x + b in float32): about 1.4x faster than numpy's mul + add."""
    scale = _SCALE.ravel().tolist() if normalize else [1 / 255] * 3
    shift = _SHIFT.ravel().tolist() if normalize else [0.0] * 3
    out = np.empty(images.shape, np.float32) if out is None else out
    for i in range(images.shape[0]):
        for c in range(images.shape[1]):
            cv2.addWeighted(images[i, c], scale[c], images[i, c], 0.0, shift[c], dst=out[i, c], dtype=cv2.CV_32F)
    return out


def to_tensors(batch: dict, normalize: bool = True, device: torch.device | None = None,
               ring: SlotRing | None = None) -> dict:
    """The numpy batch as torch tensors on `device`. The images are already final on the CPU (the
    worker's slot itself, see SlotRing.take, or the batch's pooled `_images`); for CUDA they are
    uint8, pinned (a copy: the slot is free after it), then normalised on the GPU."""
    cuda = device is not None and device.type == "cuda"
    slot, images = batch.pop("_slot", None), batch.pop("_images", None)
    if slot is not None and cuda:
        images = torch.from_numpy(ring.array()[slot]).pin_memory()
        ring.release(*slot)
    elif slot is not None:
        images = ring.take(*slot)
    else:
        images = torch.from_numpy(images)
        images = images.pin_memory() if cuda else images
    out = {"img1": images[0], "img2": images[1]}
    for k, v in batch.items():
        out[k] = torch.from_numpy(v) if isinstance(v, np.ndarray) else v
    if cuda:
        scale, shift = ((torch.as_tensor(a, device=device) for a in (_SCALE, _SHIFT)) if normalize else
                        (torch.tensor(1 / 255, device=device), torch.tensor(0.0, device=device)))
        for k in ("img1", "img2"):
            out[k] = out[k].to(device, non_blocking=True).float().mul_(scale).add_(shift)
    if device is not None:
        out = {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in out.items()}
    return out


# --- the dataset each worker runs, and the loader ---

@dataclass
class EpochSpec:
    """Everything a worker needs for one epoch (plain data: picklable for any start method)."""
    urls: list[str]
    counts: list[int]
    epoch: int
    skip_batches: int  # of the rank's batches already consumed
    seed: int
    shuffle: bool
    shuffle_buffer: int
    rank: int
    world_size: int
    num_workers: int
    batch_size: int
    image_size: int
    ragged: str
    normalize: bool = True
    planes: str = "float32"  # what the worker writes: "float32" (final) or "uint8" (for a CUDA device)
    dct: bool = True  # decode_image's DCT scaling


class PairDataset(torch.utils.data.IterableDataset):
    """One rank's epoch as batches; a worker of a torch DataLoader (batch_size=None) makes its share."""

    def __init__(self, spec: EpochSpec, ring: SlotRing | None = None, pool: BufferPool | None = None):
        super().__init__()
        self.spec, self.ring, self.pool = spec, ring, pool

    def __iter__(self) -> Iterator[dict]:
        s = self.spec
        info = torch.utils.data.get_worker_info()
        worker, n_workers = (info.id, info.num_workers) if info else (0, 1)
        ring, tid = (self.ring, worker) if info else (None, 0)
        if n_workers != s.num_workers:
            raise RuntimeError(f"planned for {s.num_workers} workers, running in {n_workers}")
        # A DataLoader asks its workers in turn from worker 0; after k consumed batches the next
        # batch k belongs to the worker planned as k % W, so rotate the roles.
        worker = (worker + s.skip_batches) % n_workers
        nb = batches_per_rank(sum(s.counts), s.world_size, s.batch_size, s.ragged)
        first, stop, nbw = worker_range(nb, s.rank, worker, n_workers, s.batch_size)
        order = shard_order(len(s.urls), s.seed, s.epoch, s.shuffle)
        pieces = [(s.urls[i], a, b) for i, a, b in segments(s.counts, order, first, stop)]
        n = stop - first
        out_order = (buffer_order(n, s.shuffle_buffer, seeding.py_random(s.seed, s.epoch, 1, s.rank, worker, n_workers))
                     if s.shuffle else list(range(n)))
        skip = len(range(worker, s.skip_batches, n_workers)) * s.batch_size
        counters = Counters()

        params = blob_params(s.planes, s.normalize)
        pool = self.pool or BufferPool()
        shape = (2, s.batch_size, 3, s.image_size, s.image_size)

        def batch(samples):
            if ring is None:
                images = pool.get(shape, np.dtype(s.planes))
                b = collate(samples, images, params)
                b["_images"] = images
            else:
                j, images = ring.claim(tid)
                b = collate(samples, images, params)
                b["_slot"] = (tid, j)
            b["_stats"] = counters.take()
            return b

        pipeline = wds.DataPipeline(
            lambda: iter(pieces),
            lambda src: read_ranges(src, counters, fallback=[s.urls[i] for i in order]),
            lambda src: shuffled(src, out_order, skip),
            lambda src: decoded(src, s.image_size, counters, s.dct),
            wds.batched(s.batch_size, collation_fn=batch, partial=False),
        )
        return iter(pipeline)


def rank_and_world(rank: int | None, world_size: int | None) -> tuple[int, int]:
    """Explicit arguments win; else torch.distributed when initialised; else RANK/WORLD_SIZE; else 0/1."""
    r, w = 0, 1
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        r, w = torch.distributed.get_rank(), torch.distributed.get_world_size()
    elif "RANK" in os.environ and "WORLD_SIZE" in os.environ:
        r, w = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    r = r if rank is None else int(rank)
    w = w if world_size is None else int(world_size)
    if not 0 <= r < w:
        raise DatagenError(f"rank {r} is not in 0..{w - 1} (world_size {w})")
    return r, w


def _identity(x):
    return x


def _worker_init(_):
    # Deliberately no cv2.setNumThreads here: after a fork from a process whose OpenCV thread pool
    # is running, reconfiguring the pool in the child hangs (tested). Decoding is single-threaded.
    pass


def _warn(message: str) -> None:
    log.warning(message)
    warnings.warn(message, RuntimeWarning, stacklevel=3)


class PairLoader:
    """Batches of pair shards for one rank; see the module docstring for the guarantees.

    `source`: a data folder (its pairs.parquet names the shards of `split`), a brace pattern or a
    list of shard paths/URLs (counted by a header scan), or a mapping {url: sample count}.
    """

    def __init__(self, source, *, split: str = "train", batch_size: int = 20, image_size: int = 128,
                 shuffle: bool = True, shuffle_buffer: int = 1000, seed: int = 0, num_workers: int = 2,
                 rank: int | None = None, world_size: int | None = None, ragged: str = "drop",
                 normalize: bool = True, device=None, dct_scaling: bool = True):
        if ragged not in RAGGED:
            raise DatagenError(f"ragged={ragged!r}: expected one of {', '.join(RAGGED)}")
        for name, v in (("batch_size", batch_size), ("image_size", image_size), ("shuffle_buffer", shuffle_buffer)):
            if int(v) < 1:
                raise DatagenError(f"{name} must be at least 1, got {v}")
        if num_workers < 0:
            raise DatagenError(f"num_workers must be >= 0, got {num_workers}")
        self.batch_size, self.image_size, self.shuffle = int(batch_size), int(image_size), bool(shuffle)
        self.shuffle_buffer, self.seed, self.num_workers = int(shuffle_buffer), int(seed), int(num_workers)
        self.ragged, self.normalize, self.dct_scaling = ragged, bool(normalize), bool(dct_scaling)
        self.device = torch.device(device) if device is not None else None
        if self.device is not None and self.device.type == "cuda" and not torch.cuda.is_available():
            raise DatagenError(f"device={device!r} but CUDA is not available (use device=None or 'cpu')")
        self.rank, self.world_size = rank_and_world(rank, world_size)
        self.stats = {"samples": 0, "batches": 0, "corrupt_shards": 0, "skipped_samples": 0,
                      "padded_samples": 0, "dropped_samples": 0}
        self._corrupt: set[str] = set()
        self.shards = self._resolve(source, split)
        self.num_samples = sum(sh.count for sh in self.shards)
        if self.num_samples == 0:
            raise DatagenError(f"{source}: no readable samples")
        self._nb = batches_per_rank(self.num_samples, self.world_size, self.batch_size, ragged)
        if self._nb == 0:
            raise DatagenError(f"{self.num_samples} samples are fewer than world_size x batch_size = "
                               f"{self.world_size * self.batch_size}; use ragged='pad' or a smaller batch")
        slots = self._nb * self.world_size * self.batch_size
        self.dropped_per_epoch = max(0, self.num_samples - slots)  # same figure on every rank
        pad_from = max(self.num_samples, self.rank * self._nb * self.batch_size)
        self.padded_per_epoch = max(0, (self.rank + 1) * self._nb * self.batch_size - pad_from)  # this rank
        self.epoch, self._consumed = 0, 0
        self._pool = BufferPool()
        self._ring, self._ring_free = None, False  # shared-memory slots, kept across epochs

    def _resolve(self, source, split) -> list[Shard]:
        if isinstance(source, Mapping):
            return [Shard(str(u), int(n)) for u, n in source.items()]
        if isinstance(source, (str, os.PathLike)):
            s = os.fspath(source)
            if "{" not in s and not s.endswith(".tar"):
                if _is_local(s) and not os.path.isdir(s):
                    raise DatagenError(f"{s}: not a data folder or a shard path")
                return folder_shards(s, split)
        urls = expand_urls(source)
        if not urls:
            raise DatagenError(f"{source}: no shards")
        shards = []
        for u in urls:
            n, problem = scan_shard(u)
            if problem:
                self._note_corrupt(u, f"{u}: corrupt shard ({problem}): skipped, {n} readable sample(s) not used")
                self.stats["skipped_samples"] += n
                n = 0
            shards.append(Shard(u, n))
        return shards

    def _note_corrupt(self, url: str, message: str) -> None:
        if url not in self._corrupt:
            self._corrupt.add(url)
            self.stats["corrupt_shards"] = len(self._corrupt)
        _warn(message)

    def __len__(self) -> int:
        return self._nb

    def set_epoch(self, epoch: int) -> None:
        """Start `epoch` (its own shard and sample order); a no-op when it is the current epoch, so a
        resumed loader keeps its place."""
        if int(epoch) != self.epoch:
            self.epoch, self._consumed = int(epoch), 0

    def _fingerprint(self) -> dict:
        return {"num_samples": self.num_samples, "shards": len(self.shards), "seed": self.seed,
                "world_size": self.world_size, "num_workers": max(1, self.num_workers),
                "batch_size": self.batch_size, "shuffle": self.shuffle, "shuffle_buffer": self.shuffle_buffer,
                "ragged": self.ragged}

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "batches": self._consumed, **self._fingerprint()}

    def load_state_dict(self, d: Mapping[str, Any]) -> None:
        diff = [f"{k}: saved {d.get(k)!r}, now {v!r}" for k, v in self._fingerprint().items() if d.get(k) != v]
        if diff:
            raise DatagenError("loader state does not match this loader (" + "; ".join(diff) + ")")
        if not 0 <= int(d["batches"]) <= self._nb:
            raise DatagenError(f"loader state: batches {d['batches']} not in 0..{self._nb}")
        # a state saved after an epoch's last batch stays there: iterating yields nothing and moves on
        self.epoch, self._consumed = int(d["epoch"]), int(d["batches"])

    def _spec(self) -> EpochSpec:
        return EpochSpec([sh.url for sh in self.shards], [sh.count for sh in self.shards], self.epoch,
                         self._consumed, self.seed, self.shuffle, self.shuffle_buffer, self.rank,
                         self.world_size, max(1, self.num_workers), self.batch_size, self.image_size,
                         self.ragged, self.normalize, "uint8" if self._cuda() else "float32", self.dct_scaling)

    def _cuda(self) -> bool:
        return self.device is not None and self.device.type == "cuda"

    def _absorb(self, stats: dict) -> None:
        for k, v in stats["counts"].items():
            self.stats[k] = self.stats.get(k, 0) + v
        for url, message in stats["events"]:
            if url:
                self._note_corrupt(url, message)
            else:
                _warn(message)

    def __iter__(self) -> Iterator[dict]:
        if self._consumed >= self._nb:  # resumed at the very end of an epoch
            self.epoch, self._consumed = self.epoch + 1, 0
            return
        spec = self._spec()
        if spec.skip_batches == 0:
            self.stats["dropped_samples"] += self.dropped_per_epoch
            self.stats["padded_samples"] += self.padded_per_epoch
        ring = self._slot_ring() if self.num_workers > 0 else None
        dataset = PairDataset(spec, ring, self._pool)
        if self.num_workers == 0:
            it = iter(dataset)
        else:
            # batch_size=None and no conversion: the workers' numpy batches come through as they are
            it = iter(torch.utils.data.DataLoader(dataset, batch_size=None, num_workers=self.num_workers,
                                                  collate_fn=_identity, worker_init_fn=_worker_init))
        try:
            for batch in it:
                self._absorb(batch.pop("_stats"))
                self._consumed += 1
                self.stats["batches"] += 1
                self.stats["samples"] += len(batch["pair_id"])
                yield to_tensors(batch, self.normalize, self.device, ring)
            if self._consumed != self._nb:
                raise RuntimeError(f"rank {self.rank} made {self._consumed} batches, planned {self._nb}")
            self.epoch, self._consumed = self.epoch + 1, 0
        finally:
            shutdown = getattr(it, "_shutdown_workers", None)
            if shutdown:
                shutdown()
                self._ring_free = True  # its workers are gone: the next epoch may reuse it

    def _slot_ring(self) -> SlotRing:
        shape = (2, self.batch_size, 3, self.image_size, self.image_size)
        dtype = torch.uint8 if self._cuda() else torch.float32
        ring, free, self._ring_free = self._ring, self._ring_free, False
        if not (ring is not None and free and ring.fits(self.num_workers, shape, dtype) and ring.reset()):
            ring = self._ring = SlotRing(self.num_workers, 4, shape, dtype)
        return ring
