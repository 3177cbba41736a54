"""The one seeding helper: every random stream is a SeedSequence of (seed, keys...).

A seed fixes everything, and each purpose draws from a stream of its own, so adding a draw in one
place never shifts another's. Keys are integers; `name_key` turns an id (a panorama's) into one,
`tag_key` a short fixed purpose name ("same", "cross", ...).
"""
from __future__ import annotations

import hashlib
import random
import zlib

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
