"""Is a split's order independent of its labels? Block composition and chi-square tests.

A streaming loader shuffles only locally (shard order plus a buffer), so the pairs of a split
must be written as a uniformly random permutation: every shard and every run of consecutive
pairs a random draw of the split. Under that null the counts of a label's categories over the
blocks of the order are multivariate hypergeometric, and Pearson's chi-square test of
homogeneity on the blocks x categories table is its test (conditional on the margins: the
permutation null itself). Blocks are the shards and `BLOCKS` equal runs; labels are the overlap
class, same/cross, scene and panorama (in up to `GROUPS` groups by a hash of the id) and the
angle and translation (in quartiles). `p` is the smallest p-value times the number of tests
(Bonferroni): the chance that a random order scores this low, at most.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np
from scipy.special import chdtrc  # the chi-square survival function (scipy.stats costs 0.8 s to import)

from datagen import geometry as geo

BLOCKS = 10         # equal runs of the order, besides the shards
GROUPS = 8          # ids (scenes, panoramas) with more distinct values are hashed into this many groups
MIN_EXPECTED = 5.0  # categories expected fewer times per block are pooled (the chi-square rule)
ALPHA = 1e-6        # verify reports an order whose p is below this (a random order: 1 in a million)


@dataclass
class BlockTest:
    label: str
    blocks: str     # "shards" or "runs"
    chi2: float
    df: int
    p: float
    max_z: float    # largest standardised count of one category in one block


@dataclass
class SplitOrder:
    split: str
    n: int
    runs: list = field(default_factory=list)     # per run of the order: (first, last+1, overlap shares, cross share)
    tests: list = field(default_factory=list)    # BlockTest
    p: float = 1.0

    def worst(self) -> BlockTest | None:
        return min(self.tests, key=lambda t: t.p, default=None)

    def __str__(self) -> str:
        lines = [f"{self.split}: order vs labels over {len(self.runs)} runs of {self.n} pairs: "
                 f"p = {self.p:.3g}" + ("" if self.p >= ALPHA else "  ORDER DEPENDS ON THE LABELS")]
        head = " ".join(f"{c:>6}" for c in geo.OVERLAP_CLASSES)
        lines.append(f"  {'pairs':>17} {head}  {'cross':>6}")
        for a, b, shares, cross in self.runs:
            lines.append(f"  {a:>8}-{b - 1:<8} " + " ".join(f"{s:6.1%}" for s in shares) + f"  {cross:6.1%}")
        w = self.worst()
        if w is not None:
            lines.append(f"  least random: {w.label} across {w.blocks} (chi2 {w.chi2:.1f}, df {w.df}, "
                         f"p {w.p:.3g}, largest |z| {w.max_z:.1f})")
        return "\n".join(lines)


def categories(values: np.ndarray, kind: str) -> np.ndarray:
    """Small integer codes of a label: classes as they are, ids hashed into groups, numbers in quartiles."""
    values = np.asarray(values)
    if kind == "number":
        v = values.astype(np.float64)
        edges = np.unique(np.quantile(v, [0.25, 0.5, 0.75])) if len(v) else np.zeros(0)
        return np.searchsorted(edges, v, side="right")
    uniq, inv = np.unique(values.astype(str), return_inverse=True)
    if kind == "id" and len(uniq) > GROUPS:
        group = np.array([zlib.crc32(u.encode("utf-8")) % GROUPS for u in uniq.tolist()])
        return group[inv]
    return inv


def block_codes(block: np.ndarray) -> np.ndarray:
    """Blocks numbered in order of appearance; one under half the median size (a split's last,
    short shard) joins the block before it."""
    block = np.asarray(block)
    if not len(block):
        return np.zeros(0, np.int64)
    head = np.r_[True, block[1:] != block[:-1]]
    b = np.cumsum(head) - 1
    sizes = np.bincount(b)
    small = np.flatnonzero(sizes < 0.5 * np.median(sizes))
    target = np.arange(len(sizes))
    for k in small[small > 0]:
        target[k] = target[k - 1]
    return np.unique(target, return_inverse=True)[1][b]


def block_test(codes: np.ndarray, block: np.ndarray, label: str, blocks: str) -> BlockTest | None:
    """Chi-square test of homogeneity of `codes` over `block` (both per pair); None if it cannot tell."""
    b = block_codes(block)
    _, c = np.unique(codes, return_inverse=True)
    nb, nc = int(b.max(initial=-1)) + 1, int(c.max(initial=-1)) + 1
    if nb < 2 or nc < 2:
        return None
    table = np.bincount(b * nc + c, minlength=nb * nc).reshape(nb, nc).astype(np.float64)
    rows, cols, n = table.sum(1), table.sum(0), table.sum()
    # pool the rarest categories until each is expected MIN_EXPECTED times in the smallest block
    need = MIN_EXPECTED * n / rows.min()
    order = np.argsort(cols, kind="stable")
    k, pool = 0, 0.0
    while k < len(order) and (cols[order[k]] < need or 0 < pool < need):
        pool, k = pool + cols[order[k]], k + 1
    parts = [table[:, order[k:]]] + ([table[:, order[:k]].sum(1, keepdims=True)] if k and pool >= need else [])
    table = np.hstack(parts)
    cols = table.sum(0)
    if table.shape[1] < 2:
        return None
    expected = np.outer(rows, cols) / n
    chi2 = float(((table - expected) ** 2 / expected).sum())
    df = (nb - 1) * (table.shape[1] - 1)
    # hypergeometric variance of one block's count of one category
    var = expected * (1 - cols / n)[None, :] * ((n - rows) / max(n - 1, 1))[:, None]
    z = np.abs(table - expected) / np.sqrt(np.maximum(var, 1e-300))
    return BlockTest(label, blocks, chi2, df, float(chdtrc(df, chi2)), float(z.max()))


LABELS = (("overlap", "class"), ("cross", "class"), ("scene", "id"), ("panorama", "id"), ("angle", "number"),
          ("translation", "number"))


def split_labels(cols: dict, m: np.ndarray) -> dict[str, tuple[np.ndarray, str]]:
    """The labels tested, for the rows m of a pairs table (pairs.parquet columns)."""
    pano1 = np.asarray(cols["pano1"])[m]
    out = {"overlap": np.asarray(cols["overlap"])[m], "cross": pano1 != np.asarray(cols["pano2"])[m],
           "scene": np.asarray(cols["scene1"])[m], "panorama": pano1,
           "angle": np.asarray(cols["angle_deg"])[m], "translation": np.asarray(cols["translation_m"])[m]}
    return {name: (out[name], kind) for name, kind in LABELS}


def split_order(cols: dict, split: str, blocks: int = BLOCKS) -> SplitOrder:
    """The order tests of one split; rows of `cols` are in pairs.parquet order (the split's order)."""
    m = np.asarray(cols["split"]) == split
    n = int(m.sum())
    out = SplitOrder(split, n)
    if n == 0:
        return out
    labels = split_labels(cols, m)
    runs = min(blocks, max(1, n // 50))
    run = np.arange(n) * runs // n
    overlap, cross = labels["overlap"][0], labels["cross"][0]
    for r in range(runs):
        sel = run == r
        idx = np.flatnonzero(sel)
        out.runs.append((int(idx[0]), int(idx[-1]) + 1,
                         [float(np.mean(overlap[sel] == c)) for c in geo.OVERLAP_CLASSES], float(cross[sel].mean())))
    blockings = [("runs", run)]
    if "shard" in cols:
        blockings.append(("shards", np.asarray(cols["shard"])[m]))
    for name, (values, kind) in labels.items():
        codes = categories(values, kind)
        for what, block in blockings:
            t = block_test(codes, block, name, what)
            if t is not None:
                out.tests.append(t)
    if out.tests:
        out.p = min(1.0, min(t.p for t in out.tests) * len(out.tests))
    return out


def order_report(cols: dict, splits=("train", "test"), blocks: int = BLOCKS) -> dict[str, SplitOrder]:
    return {s: split_order(cols, s, blocks) for s in splits}
