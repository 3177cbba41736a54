"""Which candidate pairs are kept: the overlap mix and --test-pairs, exact, from counts alone.

Choosing pairs and ordering them use independent randomness. Every candidate has an *order key*
(a seeded 64-bit hash of its identity) and a *selection key* (a hash of the order key under
another purpose): the pairs of a split are written in order of the order key (a global shuffle
that needs no global sort), and each cut keeps a uniformly random subset chosen by the
selection key alone, so what is kept never shows in where it lands.

Quotas: the overlap mix fixes how many pairs each (split, kind, class) cell keeps; --test-pairs
then scales the test cells down together (largest remainders), so the test split has the mix's
shares too. Strata are the 2**STRATA_BITS ranges of the order key's top bits, buckets are unions
of strata: the driver splits each cell's quota over the strata by one seeded multivariate
hypergeometric draw on their counts (`plan_cuts`), and each stratum keeps its share with the
smallest selection keys (`apply_cuts`). Strata never change with the number of buckets, units or
workers, so one bucket in memory gives the very pairs, in the same order, that many buckets do.

The driver's side of it: the units' statistics merged (`merge_stats`), the pairs the mix aims at
(`mix_targets`), the cuts planned from every unit's counts (`plan_run`) and the notes on what was
kept against what was asked (`selection_notes`); a shuffle's side: the kept rows of its bucket
in their final order (`kept_in_order`).
"""
from __future__ import annotations

import numpy as np

from datagen import DatagenError
from datagen import geometry as geo
from datagen.pairs.options import PairParams
from datagen.runtime import seeding
from datagen.runtime.seeding import combine, purpose
from datagen.shards.pairs import CROSS, SAME

KIND_TEXT = ("same-panorama", "cross-panorama")
SPLIT_TEXT = ("train", "test")
STRATA_BITS = 12  # 4,096 strata; buckets never outnumber them
CELLS = 12  # (split, kind, overlap class); an angle-balanced mix has 4 x its bins


def key_order(key: np.ndarray) -> np.ndarray:
    """np.argsort(key, kind="stable"), by the ~2x faster unstable sort where no two keys are equal."""
    key = np.asarray(key, np.uint64)
    order = np.argsort(key)
    ks = key[order]
    return np.argsort(key, kind="stable") if len(ks) and bool((ks[1:] == ks[:-1]).any()) else order


def bucket_of(key: np.ndarray, bits: int) -> np.ndarray:
    """Bucket of each key: its top `bits` bits (buckets are key ranges, in order)."""
    if bits == 0:
        return np.zeros(len(key), np.int64)
    return (np.asarray(key, np.uint64) >> np.uint64(64 - bits)).astype(np.int64)


def cell_of(split, kind, cls, classes: int = 3) -> np.ndarray:
    return (np.asarray(split, np.int64) * 2 + np.asarray(kind, np.int64)) * classes + np.asarray(cls, np.int64)


def cell_counts(split, kind, cls, classes: int = 3) -> np.ndarray:
    """Pairs per (split, kind, class)."""
    return np.bincount(cell_of(split, kind, cls, classes), minlength=4 * classes).reshape(2, 2, classes)


def stratum_counts(key, split, kind, cls, classes: int = 3) -> np.ndarray:
    """Candidates per (stratum, split, kind, class); `classes`: the overlap classes (3) or the angle bins."""
    flat = bucket_of(key, STRATA_BITS) * (4 * classes) + cell_of(split, kind, cls, classes)
    return np.bincount(flat, minlength=(1 << STRATA_BITS) * 4 * classes).reshape(1 << STRATA_BITS, 2, 2, classes)


def selection_keys(key: np.ndarray, seed: int) -> np.ndarray:
    """The selection key of each order key: a hash under its own purpose, independent of the order."""
    return combine(purpose(seed, "select"), np.asarray(key, np.uint64))


def mix_quota(avail: np.ndarray, total: int, weights: dict, mix: str, what: str, notes: list[str]) -> np.ndarray:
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
        notes.append(f"--overlap-mix {mix}: {int(quota.sum())} {what} pairs of {total} asked: only "
                     f"{int(avail[k])} {what} candidates are {geo.OVERLAP_CLASSES[k]!r}, so every class "
                     "is scaled down to keep the shares")
    return quota


def apportion(total: int, sizes: np.ndarray) -> np.ndarray:
    """`total` split over cells in proportion to `sizes` (largest remainders; ties to the lower cell)."""
    sizes = np.asarray(sizes, np.int64)
    whole = int(sizes.sum())
    if total >= whole:
        return sizes.copy()
    exact = sizes.astype(np.float64).ravel() * (total / whole)
    out = np.floor(exact).astype(np.int64)
    rest = total - int(out.sum())
    out[np.argsort(-(exact - out), kind="stable")[:rest]] += 1
    return out.reshape(sizes.shape)


def flat_quota(avail: np.ndarray, total: int) -> np.ndarray:
    """Pairs to keep per angle bin for a flat histogram: the same count L in every bin that has L
    candidates, all of its candidates in a bin that has fewer (the shortfall goes to the others: L is
    the largest level whose sum stays within `total`)."""
    avail = np.asarray(avail, np.int64)
    total = min(int(total), int(avail.sum()))
    lo, hi = 0, int(avail.max()) if len(avail) else 0
    while lo < hi:  # the largest L with sum(min(avail, L)) <= total
        mid = (lo + hi + 1) // 2
        lo, hi = (mid, hi) if int(np.minimum(avail, mid).sum()) <= total else (lo, mid - 1)
    return np.minimum(avail, lo)


def _flat_note(mix: str, what: str, avail: np.ndarray, quota: np.ndarray, total: int) -> str | None:
    if quota.max() == 0:
        return (f"--overlap-mix {mix}: no {what} pair of {total} asked: fewer than one a bin for the "
                f"{int((avail > 0).sum())} bins with candidates")
    short = np.flatnonzero(quota < quota.max())
    if not len(short) and int(quota.sum()) == total:
        return None
    head = f"--overlap-mix {mix}: {int(quota.sum())} {what} pairs of {total} asked, {int(quota.max())} per bin"
    if not len(short):
        return f"{head} in all {len(quota)} bins (the rest, under one a bin, left out: the bins stay equal)"
    w = 180 // len(quota)
    shown = ", ".join(f"{b * w}-{(b + 1) * w} deg: {int(avail[b])}" for b in short[:6]) + (" ..." if len(short) > 6 else "")
    return (f"{head}; {len(short)} of {len(quota)} bins have fewer candidates and give all they have ({shown}), "
            "the others make up the shortfall")


def quotas(totals: np.ndarray, want: np.ndarray, weights: dict | None, test_pairs: int, mix: str,
           notes: list[str], flat: bool = False) -> np.ndarray:
    """Pairs kept per (split, kind, class) from the candidates per cell (2, 2, classes); `flat`: the
    classes are angle bins and every (split, kind) keeps a flat histogram (`flat_quota`)."""
    totals = np.asarray(totals, np.int64)
    quota = totals.copy()
    if flat:
        for k in range(len(KIND_TEXT)):
            quota[0, k] = flat_quota(totals[0, k], int(want[0, k]))
            quota[1, k] = flat_quota(totals[1, k], int(want[1, k]))
        test = apportion(int(test_pairs), quota[1].sum(axis=1))  # --test-pairs over the kinds, then flat again
        for k in range(len(KIND_TEXT)):
            quota[1, k] = flat_quota(quota[1, k], int(test[k]))
        for s in range(2):
            for k, kind in enumerate(KIND_TEXT):
                asked = int(want[s, k]) if s == 0 else int(test[k])
                note = _flat_note(mix, f"{SPLIT_TEXT[s]} {kind}", totals[s, k], quota[s, k], asked) if asked else None
                if note:
                    notes.append(note)
        return quota
    if weights is not None:
        w = np.array([weights[c] for c in geo.OVERLAP_CLASSES])
        for k, kind in enumerate(KIND_TEXT):
            avail = totals[:, k].sum(axis=0)
            empty = [c for c in range(3) if w[c] > 0 and avail[c] == 0]
            if want[:, k].sum() > 0 and avail.sum() and empty:
                drawn = ", ".join(f"{c} {n}" for c, n in zip(geo.OVERLAP_CLASSES, avail.tolist()))
                c = geo.OVERLAP_CLASSES[empty[0]]
                raise DatagenError(f"--overlap-mix {mix}: no {kind} candidate pair is in the {c!r} class "
                                   f"(candidates: {drawn}); give {c} weight 0 (e.g. {c}=0) or render other views")
            for s in range(2):
                quota[s, k] = mix_quota(totals[s, k], int(want[s, k]), weights, mix, f"{SPLIT_TEXT[s]} {kind}",
                                        notes)
    quota[1] = apportion(int(test_pairs), quota[1])  # --test-pairs: every test cell scaled alike
    return quota


def plan_cuts(counts: np.ndarray, want: np.ndarray, weights: dict | None, test_pairs: int, mix: str,
              notes: list[str], seed: int, flat: bool = False) -> np.ndarray:
    """Pairs kept per (stratum, split, kind, class), from the candidate counts of the same shape (the
    classes: the 3 overlap classes, or more, the angle bins of an angle-balanced mix).

    `want` (split, kind): the pairs the mix aims at. Each cell's quota goes to the strata by a
    multivariate hypergeometric draw (seeded by the cell), so the kept pairs of a cell are a
    uniformly random subset of its candidates.
    """
    counts = np.asarray(counts, np.int64)
    cells = 4 * counts.shape[-1]
    quota = quotas(counts.sum(axis=0), np.asarray(want, np.int64), weights, test_pairs, mix, notes, flat=flat)
    keep = counts.copy()
    flat_counts, flat_keep = counts.reshape(len(counts), cells), keep.reshape(len(counts), cells)
    for cell, q in enumerate(quota.ravel().tolist()):
        if q < int(flat_counts[:, cell].sum()):
            rng = seeding.generator(seed, seeding.tag_key("strata"), cell)
            flat_keep[:, cell] = rng.multivariate_hypergeometric(flat_counts[:, cell], q, method="marginals")
    return keep


def apply_cuts(key, split, kind, cls, keep: np.ndarray, first_stratum: int, seed: int) -> np.ndarray:
    """Indices of the kept candidates of one bucket (strata first_stratum ..), in order of key.

    `keep`: pairs kept per (stratum of the bucket, split, kind, class); each stratum's cell keeps
    that many of its candidates, those with the smallest selection keys.
    """
    key = np.asarray(key, np.uint64)
    classes = np.shape(keep)[-1]
    group = (bucket_of(key, STRATA_BITS) - first_stratum) * (4 * classes) + cell_of(split, kind, cls, classes)
    by_group = np.lexsort((selection_keys(key, seed), group))
    g = group[by_group]
    start = np.flatnonzero(np.r_[True, g[1:] != g[:-1]]) if len(g) else np.zeros(0, np.int64)
    rank = np.arange(len(g)) - np.repeat(start, np.diff(np.r_[start, len(g)]))
    kept = by_group[rank < np.asarray(keep, np.int64).reshape(-1)[g]]
    return kept[key_order(key[kept])]


def kept_in_order(key, split, kind, cls, keep: np.ndarray, first_stratum: int, seed: int) -> np.ndarray:
    """apply_cuts, then train before test (each still in order of key): a bucket's rows as written."""
    idx = apply_cuts(key, split, kind, cls, keep, first_stratum, seed)
    return idx[np.argsort(np.asarray(split)[idx], kind="stable")]


# --- the driver: the units' statistics, the plan, the notes ---

def mix_targets(stats: dict, params: PairParams) -> np.ndarray:
    """The pairs the mix aims at per (split, kind): the same-panorama pairs asked for, and the cross
    candidates over the candidate factor (divided once, after the units' counts are summed, so the
    partition into units never changes it)."""
    want = np.asarray(stats.get("want", np.zeros((2, 2))), np.int64).copy()
    want[:, CROSS] //= params.factor
    return want


def merge_stats(a: dict, b: dict) -> dict:
    """Two units' statistics as one (counts add, the shortest panorama's pair count is the minimum)."""
    out = dict(a)
    for k, v in b.items():
        if k not in out or out[k] is None:
            out[k] = v
        elif v is None:
            continue
        elif k == "same_lo":
            out[k] = min(out[k], v)
        elif k == "same_hi":
            out[k] = max(out[k], v)
        elif k == "want":
            out[k] = (np.asarray(out[k]) + np.asarray(v)).tolist()
        else:
            out[k] = out[k] + v
    return out


def plan_run(counts: np.ndarray, stats: dict, params: PairParams, rule, notes: list[str]) -> np.ndarray:
    """Pairs kept per (stratum, split, kind, class), from every unit's candidate counts and merged
    statistics; the notes on what the cuts could not give are added to `notes`."""
    keep = plan_cuts(counts, mix_targets(stats, params), params.weight_map, params.test_pairs, params.mix, notes,
                     params.seed, flat=params.angle_bins > 0)  # from the params: angle:60 has 3 bins too
    notes += selection_notes(stats, keep, params, rule)
    return keep


def selection_notes(stats: dict, keep: np.ndarray, params: PairParams, rule) -> list[str]:
    notes = []
    kept = keep.sum(axis=(0, 3))  # split, kind
    if params.pairs_per_pano is not None and stats.get("same_short"):
        lo, hi = stats["same_lo"], stats["same_hi"]
        notes.append(f"--pairs-per-pano {params.pairs_per_pano}: {stats['same_short']} of {stats['panos']} "
                     f"panorama(s) have fewer distinct view pairs (k views: k(k-1)/2 = {lo}"
                     f"{f'..{hi}' if hi > lo else ''}): {stats['same_possible']} same-panorama pairs possible "
                     f"of {stats['same_asked']} asked, {int(kept[:, SAME].sum())} drawn")
    if params.max_translation is not None:
        if params.cross_pairs_per_pano is not None and stats.get("short_edges"):
            notes.append(f"--cross-pairs-per-pano {params.cross_pairs_per_pano}: {stats['short_edges']} of "
                         f"{stats['edges']} neighbouring panorama pair(s) have fewer distinct view pairs than "
                         f"their share: about {stats['cross_possible']:.0f} cross pairs possible of "
                         f"{stats['cross_asked']:.0f} asked, {int(kept[:, CROSS].sum())} drawn")
        if not stats.get("edges"):
            notes.append(f"no two panoramas lie within {params.max_translation:g} m of each other: no cross pairs")
    n_test = int(keep[:, 1].sum())
    if rule[0] != "none" and n_test < params.test_pairs:
        notes.append(f"held-out scenes give only {n_test} test pairs (asked for {params.test_pairs})")
    return notes
