"""The epoch plan: pure functions of (seed, epoch, rank, worker) and the shards' sample counts.

The shard order is shuffled, the shards' samples are laid end to end, and every (rank, worker)
gets one contiguous range of that sequence, sized in whole batches. So no sample is read twice,
none is missed (except the documented ragged remainder) and every rank yields exactly the same
number of batches. The shuffle buffer's output order is computed here too, so a resumed job knows
which samples it already consumed.
"""
from __future__ import annotations

import random
from dataclasses import dataclass
from typing import Sequence

from datagen.runtime import seeding

RAGGED = ("drop", "pad")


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
    index: object = None  # sources.IndexSource: the urls are an index store's virtual shards
    run: object = None  # sources.PairRun: the pair run every sample must come from (a data folder)
    views: object = None  # decode.ViewOptions: resize, intrinsics, fields (None: the default)


@dataclass(frozen=True)
class WorkerPlan:
    """One (rank, worker)'s share of an epoch."""
    pieces: list[tuple[str, int, int]]  # (shard url, first sample, stop) in reading order
    out_order: list[int]  # the order samples leave the shuffle buffer (arrival indices)
    skip: int  # samples of out_order already consumed (a resumed epoch)
    fallback: list[str]  # shards to borrow a sample from when none of `pieces` is readable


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


def worker_plan(s: EpochSpec, worker: int) -> WorkerPlan:
    """What worker `worker` (its planned role, 0..num_workers-1) reads, in which order, and skips."""
    nb = batches_per_rank(sum(s.counts), s.world_size, s.batch_size, s.ragged)
    first, stop, _ = worker_range(nb, s.rank, worker, s.num_workers, s.batch_size)
    order = shard_order(len(s.urls), s.seed, s.epoch, s.shuffle)
    pieces = [(s.urls[i], a, b) for i, a, b in segments(s.counts, order, first, stop)]
    n = stop - first
    rng = seeding.py_random(s.seed, s.epoch, 1, s.rank, worker, s.num_workers)
    out_order = buffer_order(n, s.shuffle_buffer, rng) if s.shuffle else list(range(n))
    skip = len(range(worker, s.skip_batches, s.num_workers)) * s.batch_size
    return WorkerPlan(pieces, out_order, skip, [s.urls[i] for i in order])
