"""Drawing candidate pairs inside one unit, from the views it holds; pure functions on arrays.

A unit holds the views of its own panoramas (its *core*) and, for cross pairs, of every
panorama within 2 x max_translation of them (its halo). It draws the same-panorama pairs of
its core panoramas and the cross pairs of the neighbouring panorama pairs it *owns*: those
whose lower-keyed panorama is core. Every choice is a hash of (seed, purpose, panorama or
neighbour-pair key, counter) (datagen.pairs.keys), and a neighbour's degree is counted over
its full neighbourhood (which the 2 x max_translation halo holds), so a pair comes out the
same whichever unit draws it, and each pair is drawn by exactly one unit.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from datagen.pairs import keys as K

SAME, CROSS = 0, 1


@dataclass
class Panoramas:
    """The panoramas of a unit's views, rows sorted by (pano key, view_id)."""
    order: np.ndarray   # rows of the views table in canonical order
    start: np.ndarray   # first position (into `order`) of each panorama
    size: np.ndarray
    key: np.ndarray     # uint64 key of each panorama id

    @property
    def first_row(self) -> np.ndarray:
        return self.order[self.start]


def run_keys(ids: np.ndarray) -> np.ndarray:
    """string_keys of each element, hashing each run of equal neighbours once (views of a
    panorama usually come together)."""
    ids = np.asarray(ids)
    head = np.r_[True, ids[1:] != ids[:-1]] if len(ids) else np.zeros(0, bool)
    starts = np.flatnonzero(head)
    return np.repeat(K.string_keys(ids[starts]), np.diff(np.r_[starts, len(ids)]))


def panoramas(pano_id: np.ndarray, view_id: np.ndarray, pano_key: np.ndarray | None = None) -> Panoramas:
    key = run_keys(pano_id) if pano_key is None else np.asarray(pano_key, np.uint64)
    order = np.lexsort((np.asarray(view_id), key))
    ks = key[order]
    new = np.r_[True, ks[1:] != ks[:-1]] if len(ks) else np.zeros(0, bool)
    start = np.flatnonzero(new).astype(np.int64)
    size = np.diff(np.r_[start, len(ks)]).astype(np.int64)
    return Panoramas(order, start, size, ks[start])


@dataclass
class Drawn:
    """Candidate pairs as positions into Panoramas.order, with their identity hash."""
    a: np.ndarray
    b: np.ndarray
    ident: np.ndarray   # uint64: (kind, group key, counter) hashed; unique per pair
    stats: dict = field(default_factory=dict)


def _first_distinct(g, ctr, a, b, need):
    """Per group g (arrays sorted by (g, ctr)): the first need[g] pairs distinct in either order.

    Two view positions fix the group (a panorama, or a pair of panoramas), so (lo, hi) is the key.
    """
    lo, hi = np.minimum(a, b).astype(np.int64), np.maximum(a, b).astype(np.int64)
    n = int(hi.max()) + 1 if len(hi) else 1
    x = lo * n + hi
    by_x = np.argsort(x, kind="stable")  # np.unique(x, return_index=True) in place, its sort saved
    xs = x[by_x]
    first = np.zeros(len(x), bool)
    first[by_x[np.r_[True, xs[1:] != xs[:-1]] if len(x) else np.zeros(0, bool)]] = True
    keep = np.flatnonzero(first)
    g, ctr, a, b = g[keep], ctr[keep], a[keep], b[keep]
    starts = np.r_[0, np.flatnonzero(g[1:] != g[:-1]) + 1] if len(g) else np.zeros(0, np.int64)
    rank = np.arange(len(g)) - np.repeat(starts, np.diff(np.r_[starts, len(g)]))
    keep = rank < need[g]
    return g[keep], ctr[keep], a[keep], b[keep]


def _narrow(x: np.ndarray) -> np.ndarray:
    """int32 where the values fit (half the memory of the draws), else as given."""
    return x.astype(np.int32) if not len(x) or (x.max() < 2 ** 31 and x.min() >= -2 ** 31) else x


def _draw_rounds(need, draw, rounds: int = 12):
    """Draw counters 0, 1, ... per group until need[g] distinct pairs (or `rounds` tries)."""
    G = len(need)
    nxt = np.zeros(G, np.int64)
    g = ctr = a = b = np.zeros(0, np.int32)
    for _ in range(rounds):
        short = need - np.bincount(g, minlength=G)
        if not (short > 0).any():
            break
        extra = np.where(short > 0, np.ceil(short * 1.3).astype(np.int64) + 2, 0)
        gn = _narrow(np.repeat(np.arange(G), extra))
        cn = _narrow(np.repeat(nxt, extra) + (np.arange(len(gn)) - np.repeat(np.cumsum(extra) - extra, extra)))
        nxt += extra
        an, bn = (_narrow(x) for x in draw(gn, cn))
        g, ctr, a, b = (np.r_[x, y] for x, y in ((g, gn), (ctr, cn), (a, an), (b, bn)))
        # by (g, ctr): both parts are sorted so, and a group's new counters exceed its old ones,
        # so a stable sort by g alone gives lexsort((ctr, g)) (and merges two runs: fast)
        o = np.argsort(g, kind="stable")
        g, ctr, a, b = _first_distinct(g[o], ctr[o], a[o], b[o], need)
    return g, ctr, a, b


def same_pairs(p: Panoramas, target: np.ndarray, tag: np.uint64, order_tag: np.uint64) -> Drawn:
    """`target[i]` distinct pairs of two distinct views of panorama i (capped at k(k-1)/2)."""
    combos = p.size * (p.size - 1) // 2
    target = np.minimum(target, combos)
    dense = target * 2 >= combos  # near-exhaustive: rank every pair by its hash, keep the first
    out = []
    for k in np.unique(p.size[dense & (target > 0)]):
        idx = np.flatnonzero(dense & (p.size == k) & (target > 0))
        ia, ib = np.triu_indices(int(k), 1)
        c = np.arange(len(ia), dtype=np.uint64)
        h = K.combine(tag, p.key[idx][:, None], c[None, :])
        rank = np.argsort(h, axis=1, kind="stable")
        take = np.arange(len(ia))[None, :] < target[idx][:, None]
        row, _ = np.nonzero(take)
        cc = rank[take]
        swap = (h[row, cc] & np.uint64(1)) == 1
        a = p.start[idx][row] + np.where(swap, ib[cc], ia[cc])
        b = p.start[idx][row] + np.where(swap, ia[cc], ib[cc])
        out.append((_narrow(idx[row]), cc.astype(np.int64), _narrow(a), _narrow(b)))

    def draw(g, ctr):
        h = K.combine(tag, p.key[g], ctr.astype(np.uint64) + np.uint64(1 << 40))
        k = p.size[g]
        a = np.floor(K.uniform(h) * k).astype(np.int64)
        b = np.floor(K.uniform(K.mix64(h)) * (k - 1)).astype(np.int64)
        b += b >= a
        return p.start[g] + a, p.start[g] + b

    g, ctr, a, b = _draw_rounds(np.where(dense, 0, target), draw)
    out.append((g, ctr.astype(np.int64) + (1 << 40), a, b))
    g, ctr, a, b = (np.concatenate(x) for x in zip(*out))
    ident = K.combine(order_tag, np.uint64(SAME), p.key[g], ctr.astype(np.uint64))
    return Drawn(a, b, ident)


def cross_pairs(p: Panoramas, pos, split, core, per_pano, max_t, min_t, tag: np.uint64, order_tag: np.uint64,
                factor: int = 1) -> Drawn:
    """View pairs of two panoramas within [min_t, max_t] m, same split, for the neighbour pairs owned.

    Each neighbour pair (p, q) gets per_pano/2 * (1/deg p + 1/deg q) view pairs (stochastically
    rounded by its own hash), so a panorama takes part in ~per_pano cross pairs however many
    neighbours it has; view 1 comes from p or q at random. `per_pano` already holds the
    candidate `factor`; the stats report the ask without it.
    """
    e = cKDTree(pos).query_pairs(r=float(max_t), output_type="ndarray").astype(np.int64)
    if len(e):
        d = np.linalg.norm(pos[e[:, 1]] - pos[e[:, 0]], axis=1)
        ok = (split[e[:, 0]] == split[e[:, 1]]) & (d <= max_t)
        if min_t:
            ok &= d >= min_t
        e = e[ok]
    deg = np.bincount(e.ravel(), minlength=len(pos)).astype(np.float64)
    lo_first = p.key[e[:, 0]] < p.key[e[:, 1]]
    u, v = np.where(lo_first, e[:, 0], e[:, 1]), np.where(lo_first, e[:, 1], e[:, 0])
    own = core[u]
    u, v = u[own], v[own]
    o = np.lexsort((p.key[v], p.key[u]))  # canonical order: never the tree's
    u, v = u[o], v[o]
    want = 0.5 * (per_pano[u] / np.maximum(deg[u], 1) + per_pano[v] / np.maximum(deg[v], 1))
    ekey = K.combine(p.key[u], p.key[v])
    need = np.floor(want + K.uniform(K.combine(tag, ekey))).astype(np.int64)
    cap = p.size[u] * p.size[v]
    need = np.minimum(need, cap)
    base = want / factor
    stats = {"edges": int(len(u)), "short_edges": int(np.sum(base > cap)), "cross_asked": float(base.sum()),
             "cross_possible": float(np.minimum(base, cap).sum())}

    def draw(g, ctr):
        h = K.combine(tag, ekey[g], ctr.astype(np.uint64) + np.uint64(1))
        h2 = K.mix64(h)
        a = p.start[u[g]] + np.floor(K.uniform(h) * p.size[u[g]]).astype(np.int64)
        b = p.start[v[g]] + np.floor(K.uniform(h2) * p.size[v[g]]).astype(np.int64)
        swap = (h2 & np.uint64(1)) == 1
        return np.where(swap, b, a), np.where(swap, a, b)

    g, ctr, a, b = _draw_rounds(need, draw, rounds=6)
    ident = K.combine(order_tag, np.uint64(CROSS), ekey[g], ctr.astype(np.uint64))
    return Drawn(a, b, ident, stats)
