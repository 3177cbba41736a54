"""A worker's pipeline stages (webdataset style: each takes an iterator and yields):

    pieces -> read_samples (tar members, still encoded) -> shuffled (replays a seeded buffer order)
           -> decoded (pixels + checked labels) -> batched (slots.collate)

Every stage yields exactly as many items as the plan says: a sample lost to a corrupt shard or
rejected as bad data is replaced by a repeat of a good one (counted and reported), so every rank
keeps its batch count and no DDP rank waits for another.
"""
from __future__ import annotations

from typing import Any, Iterable, Iterator, Sequence

import numpy as np

from datagen import DatagenError, storage
from datagen.loader import decode
from datagen.loader.sources import READ_ERRORS, DatasetChanged, PairRun, check_run, missing_members
from datagen.shards.tar import tar_samples


class Counters:
    """Per-worker counts and warnings, handed to the main process with the next batch."""

    def __init__(self):
        self.counts: dict[str, int] = {}
        self.events: list[tuple[str, str]] = []  # (corrupt shard's url or "", message)

    def add(self, name: str, n: int = 1) -> None:
        self.counts[name] = self.counts.get(name, 0) + n

    def take(self) -> dict:
        out = {"counts": self.counts, "events": self.events}
        self.counts, self.events = {}, []
        return out


class BadSample(dict):
    """A sample found bad when read (members that are not one whole sample; an index-store view
    that is not its JPEG): decoding it raises SampleError, so it takes the decode stage's one
    bad-data path (skipped, counted, named) at its place in the output order."""

    def __init__(self, problem: str):
        super().__init__()
        self.problem = problem

    def __getitem__(self, key):
        raise decode.SampleError(self.problem)


def read_samples(pieces: Iterable[tuple[str, int, int]], counters: Counters,
                 fallback: Sequence[str] = (), run: PairRun | None = None) -> Iterator[tuple[str, str, dict]]:
    """(shard url, key, {ext: bytes}) for samples start..stop-1 of each (url, start, stop) piece:
    exactly sum(stop - start) of them. Members that do not form one whole sample (a part missing,
    repeated, or interleaved with another key's) give a BadSample; samples lost to a corrupt shard
    become repeats of a good one, unless dataset.json says the folder was re-paired meanwhile
    (`run`): then DatasetChanged."""
    last, pending = None, 0
    for url, start, stop in pieces:
        given, problem = 0, None
        try:
            with storage.open_stream(url) as f:
                for key, parts, bad in tar_samples(f, start, stop):
                    given += 1
                    bad = bad or (missing_members(parts) and f"lacks {missing_members(parts)}")
                    if bad:
                        yield url, key, BadSample(bad)
                        continue
                    last = (url, key, parts)
                    yield last
                    for _ in range(pending):
                        counters.add("padded_samples")
                        yield last
                    pending = 0
        except READ_ERRORS as e:  # an unreadable shard: skip, count, keep the batch count
            problem = f"{type(e).__name__}: {e}"
            check_run(run)  # gone because the folder is being re-paired: stop instead
        lost = (stop - start) - given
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
        last = _first_sample(fallback, run)
        for _ in range(pending):
            counters.add("padded_samples")
            yield last


def _first_sample(urls: Sequence[str], run: PairRun | None = None) -> tuple[str, str, dict]:
    """Nothing readable in a worker's range: borrow the first complete sample of any shard (none
    anywhere while the folder is re-paired: DatasetChanged)."""
    for url in urls:
        try:
            with storage.open_stream(url) as f:
                found = next(((url, k, p) for k, p, bad in tar_samples(f) if not (bad or missing_members(p))), None)
        except READ_ERRORS:
            found = None
        if found is not None:
            return found
    check_run(run)
    raise DatagenError(f"no readable sample in any shard ({len(urls)} of them, {urls[0] if urls else 'none'} first)")


def shuffled(items: Iterable[Any], order: Sequence[int], skip: int = 0) -> Iterator[Any]:
    """Items in `order` (arrival indices, from plan.buffer_order), minus the first `skip` outputs,
    which are dropped as they arrive; holds about as many items as the buffer it replays."""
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


_UNSET = object()


def decoded(samples: Iterable[tuple[str, str, dict]], size: int, counters: Counters,
            dct: bool = True, crc: bool = True, run: PairRun | None = None,
            views: decode.ViewOptions | None = None) -> Iterator[dict]:
    """Decoded samples; one whose data is bad (decode.SampleError: undecodable image, invalid JSON
    or labels, with `crc` an image whose crc32 is not the one its JSON records) is replaced by the
    previous good one, counted and named. Any other error is a bug and propagates.

    Every sample must carry the pair run's token `run.token` (without one, the first sample's):
    another is DatasetChanged, the folder re-paired under the loader. `views`: PairLoader's resize,
    intrinsics and fields (decode.decode_pair_views); None or the default: decode.decode_pair."""
    last, pending = None, 0
    want = run.token if run is not None and run.token is not None else _UNSET
    plain = views is None or views.default
    for url, key, parts in samples:
        try:
            out = (decode.decode_pair(key, parts, size, dct, crc) if plain else
                   decode.decode_pair_views(key, parts, size, views, dct, crc))
        except decode.SampleError as e:
            counters.add("bad_samples")
            counters.add("skipped_samples")
            counters.add("padded_samples")
            counters.events.append(("", f"{url}: sample {key}: {e}: skipped, replaced by a repeat"))
            if last is None:
                pending += 1
            else:
                yield last
            continue
        got = out.pop("pair_run")
        if want is _UNSET:
            want = got
        elif got != want:
            where = f"{run.folder} was re-paired while this loader read it" if run else "the shards mix pair runs"
            raise DatasetChanged(f"{url}: sample {key} is from pair run {got!r}, the loader's is {want!r}: {where}; "
                                 "one epoch would mix two datasets: build a new PairLoader")
        last = out
        yield out
        for _ in range(pending):
            yield out
        pending = 0
    if pending:
        raise DatagenError("no decodable sample in this worker's range")
