"""Counter-based randomness for pairing: 64-bit hashes of (seed, purpose, id, counter).

Every random choice of the pair stage is a hash of what it is about (a panorama's key and a
draw counter, a pair of panoramas, a pair's identity) rather than a draw from a shared stream,
so a unit that sees a panorama or a neighbouring pair computes the same choice for it as any
other unit would: the partition into units never changes the result. splitmix64 is used for
mixing (fast, vectorised in numpy, good avalanche); ids become keys by blake2b.
"""
from __future__ import annotations

import hashlib

import numpy as np

from datagen.runtime import seeding

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
TOP = float(2 ** 64)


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
    """The key of one purpose under one seed ("same", "cross", "order", "scene", ...)."""
    return np.uint64(int(combine(np.uint64(seed & (2 ** 64 - 1)), np.uint64(seeding.tag_key(tag)))))


def string_keys(strings) -> np.ndarray:
    """64-bit keys of ids (blake2b, read little-endian): the same id gets the same key in every unit and run."""
    blake = hashlib.blake2b
    items = strings.tolist() if isinstance(strings, np.ndarray) else strings  # Python str: faster to walk
    digests = b"".join([blake(str(s).encode("utf-8"), digest_size=8).digest() for s in items])
    return np.frombuffer(digests, dtype="<u8").astype(np.uint64)


def uniform(h) -> np.ndarray:
    """Floats in [0, 1) from hashes (53 high bits)."""
    return (np.asarray(h, np.uint64) >> np.uint64(11)).astype(np.float64) * (1.0 / 2 ** 53)


def key_order(key: np.ndarray) -> np.ndarray:
    """np.argsort(key, kind="stable"), by the ~2x faster unstable sort where no two keys are equal."""
    key = np.asarray(key, np.uint64)
    order = np.argsort(key)
    ks = key[order]
    return np.argsort(key, kind="stable") if len(ks) and bool((ks[1:] == ks[:-1]).any()) else order
