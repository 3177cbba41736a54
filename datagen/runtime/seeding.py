"""The one seeding helper: every random stream is a SeedSequence of (seed, keys...), every random
choice made without a stream a counter-based hash of (seed, purpose, id, counter).

A seed fixes everything, and each purpose draws from a stream of its own, so adding a draw in one
place never shifts another's. Keys are integers; `name_key` turns an id (a panorama's) into one,
`tag_key` a short fixed purpose name ("same", "cross", ...).

Counter-based hashes (the pair stage): a choice that is a hash of what it is about (a panorama's
key and a draw counter, a pair of panoramas, a pair's identity) rather than a draw from a shared
stream comes out the same in whichever work unit makes it, so the partition into units never
changes the result. splitmix64 mixes (fast, vectorised in numpy, good avalanche); ids become keys
by blake2b (`string_keys`).
"""
from __future__ import annotations

import hashlib
import random
import zlib
from typing import Iterable

import numpy as np

from datagen import DatagenError

MAX_SEED = 2 ** 63 - 1


def check_seed(seed, name: str = "seed") -> int:
    """The one seed rule of every command: an integer in [0, 2**63 - 1]; distinct seeds never alias."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise DatagenError(f"{name} must be an integer, got {seed!r}")
    if not 0 <= int(seed) <= MAX_SEED:
        raise DatagenError(f"{name} {seed} is outside [0, {MAX_SEED}]")
    return int(seed)


def name_key(text: str) -> int:
    """128 bits of sha256: ids are arbitrary strings, and two must never share a stream."""
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:16], "little")


def tag_key(tag: str) -> int:
    return zlib.crc32(tag.encode("utf-8"))


def sequence(seed: int, *keys: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed), *(int(k) for k in keys)])


def generator(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng(sequence(seed, *keys))


def py_random(seed: int, *keys: int) -> random.Random:
    """A Python Random (for list shuffles in the loader) from the same kind of stream."""
    return random.Random(int(sequence(seed, *keys).generate_state(1)[0]))


# --- counter-based hashes: 64-bit keys of (seed, purpose, id, counter) ---

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)


def mix64(x) -> np.ndarray:
    """The splitmix64 finaliser, elementwise on uint64 (wrapping arithmetic)."""
    x = np.asarray(x, dtype=np.uint64)
    if x.ndim == 0:
        with np.errstate(over="ignore"):
            x = (x ^ (x >> np.uint64(30))) * _M1
            x = (x ^ (x >> np.uint64(27))) * _M2
        return x ^ (x >> np.uint64(31))
    y = x >> np.uint64(30)  # the same steps in place: two arrays instead of seven
    y ^= x
    with np.errstate(over="ignore"):
        y *= _M1
        t = y >> np.uint64(27)
        y ^= t
        y *= _M2
    np.right_shift(y, np.uint64(31), out=t)
    y ^= t
    return y


def combine(*parts) -> np.ndarray:
    """One 64-bit hash of several uint64 parts (arrays broadcast)."""
    h = np.zeros((), np.uint64)
    with np.errstate(over="ignore"):
        for p in parts:
            h = mix64(h ^ (np.asarray(p, dtype=np.uint64) + _GOLDEN))
    return h


def purpose(seed: int, tag: str) -> np.uint64:
    """The key of one purpose under one seed ("same", "cross", "order", "test-scenes", ...)."""
    return np.uint64(int(combine(np.uint64(seed & (2 ** 64 - 1)), np.uint64(tag_key(tag)))))


def string_keys(strings: Iterable) -> np.ndarray:
    """64-bit keys of ids (blake2b, read little-endian): the same id gets the same key in every unit and run."""
    blake = hashlib.blake2b
    items = strings.tolist() if isinstance(strings, np.ndarray) else strings  # Python str: faster to walk
    digests = b"".join([blake(str(s).encode("utf-8"), digest_size=8).digest() for s in items])
    return np.frombuffer(digests, dtype="<u8").astype(np.uint64)


def uniform(h) -> np.ndarray:
    """Floats in [0, 1) from hashes (53 high bits)."""
    return (np.asarray(h, np.uint64) >> np.uint64(11)).astype(np.float64) * (1.0 / 2 ** 53)
