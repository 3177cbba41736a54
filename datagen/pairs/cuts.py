"""Which candidate pairs are kept: the overlap mix and --test-pairs, exact, from counts alone.

Every candidate has an order key (a seeded 64-bit hash of its identity), and the pairs of a
split are written in order of that key: a global shuffle that needs no global sort. Both cuts
keep the candidates with the *smallest* keys: the overlap mix keeps the quota smallest of each
(split, kind, class), then --test-pairs keeps the N smallest kept test pairs. Buckets are
ranges of the key, so the driver knows from per-bucket counts how many each bucket keeps
(`plan_cuts`), and each bucket applies its share by itself (`apply_cuts`). One bucket holding
everything (select_pairs in memory) gives the same result as any number of buckets.
"""
from __future__ import annotations

import numpy as np

from datagen import DatagenError
from datagen import geometry as geo
from datagen.pairs.keys import key_order

KINDS = ("same", "cross")
KIND_TEXT = ("same-panorama", "cross-panorama")


def bucket_of(key: np.ndarray, bits: int) -> np.ndarray:
    """Bucket of each key: its top `bits` bits (buckets are key ranges, in order)."""
    if bits == 0:
        return np.zeros(len(key), np.int64)
    return (np.asarray(key, np.uint64) >> np.uint64(64 - bits)).astype(np.int64)


def mix_quota(avail: np.ndarray, total: int, weights: dict, mix: str, kind: str, notes: list[str]) -> np.ndarray:
    """Pairs to keep per overlap class so the classes come out in the shares `weights`.

    A class with too few candidates scales all classes down (noted); equal weights give exactly
    equal shares.
    """
    w = np.array([weights[c] for c in geo.OVERLAP_CLASSES])
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = min(1.0, float(np.min(np.where(w > 0, avail / (max(total, 1) * w), np.inf))))
    quota = np.floor(total * w * scale + 1e-9).astype(np.int64)
    if np.allclose(w[w > 0], w[w > 0][0]):
        quota[w > 0] = quota[w > 0].min()
    if scale < 1.0 and total > 0:
        k = int(np.argmin(np.where(w > 0, avail / np.maximum(w, 1e-300), np.inf)))
        notes.append(f"--overlap-mix {mix}: {int(quota.sum())} {kind} pairs of {total} asked: only "
                     f"{int(avail[k])} {kind} candidates are {geo.OVERLAP_CLASSES[k]!r}, so every class "
                     "is scaled down to keep the shares")
    return quota


def plan_cuts(counts: np.ndarray, want: np.ndarray, weights: dict | None, test_pairs: int, mix: str,
              notes: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """From candidate counts (bucket, split, kind, class): pairs kept per cell, test pairs per bucket.

    `want` (split, kind): the pairs the mix aims at. Returns keep (B, 2, 2, 3) and cap (B,).
    """
    counts = np.asarray(counts, np.int64)
    keep = counts.copy()
    if weights is not None:
        for k, kind in enumerate(KIND_TEXT):
            avail = counts[:, :, k].sum(axis=(0, 1))
            w = np.array([weights[c] for c in geo.OVERLAP_CLASSES])
            empty = [c for c in range(3) if w[c] > 0 and avail[c] == 0]
            if want[:, k].sum() > 0 and avail.sum() and empty:
                drawn = ", ".join(f"{c} {n}" for c, n in zip(geo.OVERLAP_CLASSES, avail.tolist()))
                c = geo.OVERLAP_CLASSES[empty[0]]
                raise DatagenError(f"--overlap-mix {mix}: no {kind} candidate pair is in the {c!r} class "
                                   f"(candidates: {drawn}); give {c} weight 0 (e.g. {c}=0) or render other views")
            for s in range(2):
                quota = mix_quota(counts[:, s, k].sum(axis=0), int(want[s, k]), weights, mix, kind, notes)
                before = np.cumsum(counts[:, s, k], axis=0) - counts[:, s, k]
                keep[:, s, k] = np.clip(quota[None, :] - before, 0, counts[:, s, k])
    kept_test = keep[:, 1].sum(axis=(1, 2))
    before = np.cumsum(kept_test) - kept_test
    cap = np.clip(int(test_pairs) - before, 0, kept_test)
    return keep, cap


def apply_cuts(key, split, kind, cls, keep_b: np.ndarray, cap_b: int) -> np.ndarray:
    """Indices of the kept candidates of one bucket, in order of key (train and test mixed)."""
    order = key_order(key)
    cell = ((np.asarray(split, np.int8) * 2 + np.asarray(kind, np.int8)) * 3 + np.asarray(cls, np.int8))[order]
    rank = np.zeros(len(order), np.int64)
    for c in np.unique(cell):
        m = cell == c
        rank[m] = np.arange(int(m.sum()))
    ok = rank < np.asarray(keep_b, np.int64).reshape(-1)[cell]
    del rank
    test = ok & (cell >= 6)  # cells 6..11: split 1
    ok &= ~test | (np.cumsum(test) <= cap_b)
    return order[ok]
