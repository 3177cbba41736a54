"""PairLoader: streaming batches of pair shards (webdataset tars), exact across ranks and DataLoader
workers.

Each epoch is a pure function of (seed, epoch) (see plan.py): every (rank, worker) reads one
contiguous range of the shuffled epoch sequence, sized in whole batches, through the stages of
stages.py, and hands each batch over in a shared-memory slot (slots.py). The main process turns
the slot into the batch's tensor without a copy (for a CUDA device the slot holds uint8,
normalised on the GPU). A resumed job drops the samples it already consumed before decoding.

Ragged policy: "drop" gives each rank floor(N / (world_size * batch_size)) full batches and leaves
out the tail of the epoch's (shuffled) order; "pad" gives ceil(...) batches and fills the last ones
with samples from the start of the epoch's order. A corrupt or truncated shard, and a sample with
bad data (an undecodable image, JSON that is not JSON, a label out of range), is skipped with a
warning naming it, and its lost samples are replaced by repeats of the reader's last good sample,
whatever `ragged` says: dropping them would need the ranks to agree, and every rank must stay at
`len(loader)` batches.

Every sample's images are checked against the crc32s its JSON records (an index store: where they are
read), and its pair run's token against the folder's (dataset.json `pair.run`): a folder re-paired
under the loader stops it with one line (sources.DatasetChanged), never an epoch of two datasets.
An error a worker raises reaches the caller as one line.

An index-store folder (`datagen pair --store index`: no pair tar) is read through the same plan:
its virtual shards are pairs.parquet's row ranges, each sample built from a row and the two view
JPEGs it points at, read by offset (index.py); the batches are those of the copied shards.
"""
from __future__ import annotations

import logging
import os
import warnings
from typing import Any, Iterator, Mapping

import numpy as np
import torch
import webdataset as wds

from datagen import DatagenError
from datagen.loader.decode import ViewOptions
from datagen.loader.plan import RAGGED, EpochSpec, batches_per_rank, worker_plan
from datagen.loader.slots import BufferPool, SlotRing, blob_params, collate, to_tensors
from datagen.loader.index import read_index_samples
from datagen.loader.sources import DatasetChanged, check_run, resolve
from datagen.loader.stages import Counters, decoded, read_samples, shuffled

log = logging.getLogger(__name__)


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
        plan = worker_plan(s, worker)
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
            lambda: iter(plan.pieces),
            (lambda src: read_index_samples(src, counters, s.index, plan.fallback, s.run)) if s.index is not None else
            (lambda src: read_samples(src, counters, plan.fallback, s.run)),
            lambda src: shuffled(src, plan.out_order, plan.skip),
            lambda src: decoded(src, s.image_size, counters, s.dct, crc=s.index is None, run=s.run, views=s.views),
            wds.batched(s.batch_size, collation_fn=batch, partial=False),
        )
        return iter(pipeline) if info is None else _reported(iter(pipeline))


def _reported(batches: Iterator[dict]) -> Iterator[dict]:
    """A worker's batches; a DatagenError (bad data it cannot skip, the folder re-paired) becomes an
    item the main process raises as one line (torch would re-raise it with the worker's traceback)."""
    try:
        yield from batches
    except DatagenError as e:
        yield {"_error": (isinstance(e, DatasetChanged), str(e))}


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


def _warn(message: str) -> None:
    log.warning(message)
    warnings.warn(message, RuntimeWarning, stacklevel=3)


class PairLoader:
    """Batches of pair shards for one rank; see the module docstring for the guarantees.

    `source`: a data folder (its pairs.parquet names the shards of `split`, or is an index store's:
    see the module docstring), a brace pattern or a
    list of shard paths/URLs (counted by a header scan), or a mapping {url: sample count}; paths
    may be local, file://, http(s):// or any fsspec URL (all through datagen.storage).
    `stats`: samples and batches delivered; corrupt_shards (an index store: unreadable view shards);
    skipped_samples (lost to a corrupt shard or bad data), of which bad_samples (an undecodable image or invalid JSON/labels); padded_samples
    (repeats standing in for them, and the "pad" policy's); dropped_samples (the "drop" policy's).
    `resize`, `intrinsics`, `fields`: views of other sizes than square (docs/loader.md): "stretch"
    (default) or "letterbox" (adds `mask1`, `mask2`: bool (B, S, S)); `intrinsics=True` adds `K1`, `K2`
    (float32 (B, 3, 3), of the images as batched); `fields=("up", "latitude")` adds `up1`, `up2`
    (float32 (B, S, S, 2)) and `latitude1`, `latitude2` (float32 (B, S, S), radians), NaN where the
    pixel has no ray or is padding. Both need the cameras a sample's JSON carries.
    """

    def __init__(self, source, *, split: str = "train", batch_size: int = 20, image_size: int = 128,
                 shuffle: bool = True, shuffle_buffer: int = 1000, seed: int = 0, num_workers: int = 2,
                 rank: int | None = None, world_size: int | None = None, ragged: str = "drop",
                 normalize: bool = True, device=None, dct_scaling: bool = True, resize: str = "stretch",
                 intrinsics: bool = False, fields=()):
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
        self.views = ViewOptions.checked(resize, intrinsics, fields, source if isinstance(source, (str, os.PathLike))
                                         else "this loader's shards")
        self.stats = {"samples": 0, "batches": 0, "corrupt_shards": 0, "skipped_samples": 0,
                      "padded_samples": 0, "dropped_samples": 0, "bad_samples": 0}
        self._corrupt: set[str] = set()
        self.shards, corrupt, self.index, self.run = resolve(source, split)
        for c in corrupt:
            self._note_corrupt(c.url, f"{c.url}: corrupt shard ({c.problem}): skipped, {c.readable} readable "
                                      "sample(s) not used")
            self.stats["skipped_samples"] += c.readable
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
        if not isinstance(d, Mapping) or any(type(d.get(k)) is not int for k in ("epoch", "batches")):
            raise DatagenError(f"loader state {str(d)[:80]!r} is not one PairLoader.state_dict() wrote")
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
                         self.ragged, self.normalize, "uint8" if self._cuda() else "float32", self.dct_scaling,
                         self.index, self.run, None if self.views.default else self.views)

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
        check_run(self.run)  # re-paired since the last epoch: stop before mixing
        spec = self._spec()
        if spec.skip_batches == 0:
            self.stats["dropped_samples"] += self.dropped_per_epoch
            self.stats["padded_samples"] += self.padded_per_epoch
        ring = self._slot_ring() if self.num_workers > 0 else None
        dataset = PairDataset(spec, ring, self._pool)
        if self.num_workers == 0:
            it = iter(dataset)
        else:
            # batch_size=None and no conversion: the workers' numpy batches come through as they are.
            # No worker_init_fn calling cv2.setNumThreads: after a fork from a process whose OpenCV
            # thread pool runs, reconfiguring the pool in the child hangs (tested).
            it = iter(torch.utils.data.DataLoader(dataset, batch_size=None, num_workers=self.num_workers,
                                                  collate_fn=_identity))
        try:
            for batch in it:
                if "_error" in batch:
                    changed, message = batch["_error"]
                    raise (DatasetChanged if changed else DatagenError)(message)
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
