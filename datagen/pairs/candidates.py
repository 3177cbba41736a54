"""A unit's candidate pairs: its views' ids as numbers, and the pairs it draws from them.

A unit holds the views of its own panoramas (its *core*) and, for cross pairs, of every
panorama within 2 x max_translation of them (its halo). It draws the same-panorama pairs of
its core panoramas and the cross pairs of the neighbouring panorama pairs it *owns*: those
whose lower-keyed panorama is core. Every choice is a hash of (seed, purpose, panorama or
neighbour-pair key, counter) (datagen.runtime.seeding), and a neighbour's degree is counted over
its full neighbourhood (which the 2 x max_translation halo holds), so a pair comes out the
same whichever unit draws it, and each pair is drawn by exactly one unit. Results never depend
on the order rows arrive in (views of a panorama are ordered by view_id) and are rows of the
unit's views table.

Ids (view_id, pano_id, the scene) are compared as Arrow compares them (exact values; view ids
ordered by their UTF-8 bytes), and turned into numbers once per unit (`view_ids`): a unit has
~10x fewer panoramas than views and far fewer scenes, so the per-view work is small.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from scipy.spatial import cKDTree

from datagen import DatagenError
from datagen.pairs.options import PairParams
from datagen.pairs.split import held_out, view_scenes
from datagen.runtime.seeding import combine, mix64, purpose, string_keys, uniform
from datagen.shards.pairs import CROSS, SAME


# --- ids as numbers ---

@dataclass
class ViewIds:
    pano_key: np.ndarray    # uint64 per view: string_keys of its pano_id
    pano_code: np.ndarray   # per view: equal exactly for equal pano_id
    view_rank: np.ndarray   # per view: orders views as their view_id does; equal only for equal view_id
    scene: np.ndarray       # per view: index into `scenes` (its scene_id, or its pano_id where none)
    scenes: pa.Array        # the distinct scene ids

    @property
    def duplicates(self) -> bool:
        return len(self.view_rank) > 0 and int(self.view_rank.max()) + 1 < len(self.view_rank)


def view_ids(table: pa.Table) -> ViewIds:
    """The string columns of a unit's views (view_id, pano_id, scene_id) as numbers."""
    for name in ("view_id", "pano_id"):
        nulls = table.column(name).null_count
        if nulls:
            raise DatagenError(f"views: {nulls} view(s) have no {name}")
    pano = pc.dictionary_encode(table.column("pano_id").combine_chunks())
    pano_code = pano.indices.to_numpy().astype(np.int32)
    rank = pc.rank(table.column("view_id"), sort_keys="ascending", tiebreaker="dense")
    scene = pc.dictionary_encode(view_scenes(table))
    return ViewIds(string_keys(pano.dictionary.to_pylist())[pano_code], pano_code,
                   rank.to_numpy().astype(np.int32) - 1, scene.indices.to_numpy().astype(np.int32), scene.dictionary)


# --- the draws ---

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


def panoramas(view_rank: np.ndarray, pano_key: np.ndarray) -> Panoramas:
    """The panoramas of views with these ranks of view_id and keys of pano_id."""
    key = np.asarray(pano_key, np.uint64)
    order = np.lexsort((np.asarray(view_rank), key))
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
        h = combine(tag, p.key[idx][:, None], c[None, :])
        rank = np.argsort(h, axis=1, kind="stable")
        take = np.arange(len(ia))[None, :] < target[idx][:, None]
        row, _ = np.nonzero(take)
        cc = rank[take]
        swap = (h[row, cc] & np.uint64(1)) == 1
        a = p.start[idx][row] + np.where(swap, ib[cc], ia[cc])
        b = p.start[idx][row] + np.where(swap, ia[cc], ib[cc])
        out.append((_narrow(idx[row]), cc.astype(np.int64), _narrow(a), _narrow(b)))

    def draw(g, ctr):
        h = combine(tag, p.key[g], ctr.astype(np.uint64) + np.uint64(1 << 40))
        k = p.size[g]
        a = np.floor(uniform(h) * k).astype(np.int64)
        b = np.floor(uniform(mix64(h)) * (k - 1)).astype(np.int64)
        b += b >= a
        return p.start[g] + a, p.start[g] + b

    g, ctr, a, b = _draw_rounds(np.where(dense, 0, target), draw)
    out.append((g, ctr.astype(np.int64) + (1 << 40), a, b))
    g, ctr, a, b = (np.concatenate(x) for x in zip(*out))
    ident = combine(order_tag, np.uint64(SAME), p.key[g], ctr.astype(np.uint64))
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
    ekey = combine(p.key[u], p.key[v])
    need = np.floor(want + uniform(combine(tag, ekey))).astype(np.int64)
    cap = p.size[u] * p.size[v]
    need = np.minimum(need, cap)
    base = want / factor
    stats = {"edges": int(len(u)), "short_edges": int(np.sum(base > cap)), "cross_asked": float(base.sum()),
             "cross_possible": float(np.minimum(base, cap).sum())}

    def draw(g, ctr):
        h = combine(tag, ekey[g], ctr.astype(np.uint64) + np.uint64(1))
        h2 = mix64(h)
        a = p.start[u[g]] + np.floor(uniform(h) * p.size[u[g]]).astype(np.int64)
        b = p.start[v[g]] + np.floor(uniform(h2) * p.size[v[g]]).astype(np.int64)
        swap = (h2 & np.uint64(1)) == 1
        return np.where(swap, b, a), np.where(swap, a, b)

    g, ctr, a, b = _draw_rounds(need, draw, rounds=6)
    ident = combine(order_tag, np.uint64(CROSS), ekey[g], ctr.astype(np.uint64))
    return Drawn(a, b, ident, stats)


# --- one unit ---

@dataclass
class Candidates:
    """One unit's candidate pairs: rows into its views table, order key, split, kind, the cuts' class
    (its overlap class, or its angle bin under an angle-balanced mix; int32/uint64/int8/int16: ~24
    bytes a pair; the class is filled in when the pairs are labelled)."""
    view1: np.ndarray
    view2: np.ndarray
    key: np.ndarray
    split: np.ndarray
    kind: np.ndarray
    cls: np.ndarray
    stats: dict = field(default_factory=dict)
    test_scenes: list = field(default_factory=list)   # held-out scenes of the core panoramas

    def take(self, idx: np.ndarray) -> "Candidates":
        return Candidates(*(getattr(self, f)[idx] for f in ("view1", "view2", "key", "split", "kind", "cls")),
                          self.stats, self.test_scenes)


def unit_candidates(views: Mapping[str, np.ndarray], ids: ViewIds, core: np.ndarray, params: PairParams,
                    rule) -> Candidates:
    """The candidates of the core panoramas (views with core True) and the cross pairs they own.

    `views`: the numeric view columns (positions for cross pairs); `ids`: the views' ids as numbers;
    `rule`: the held-out scenes (datagen.pairs.split.test_rule).
    """
    p = panoramas(ids.view_rank, ids.pano_key)
    order = p.order
    if ids.duplicates:
        raise DatagenError("views: duplicate view_id")
    scene = ids.scene
    pano_scene = scene[p.first_row]
    if (scene[order] != np.repeat(pano_scene, p.size)).any():
        raise DatagenError("views: a panorama's views carry different scene ids")
    scenes = ids.scenes.to_pylist()
    pano_split = held_out(scenes, rule, params.seed).astype(np.int8)[pano_scene]
    pano_core = np.asarray(core, bool)[p.first_row]
    stats: dict = {"panos": int(pano_core.sum())}

    seed, f = params.seed, params.factor
    order_tag = purpose(seed, "order")
    per_pano = 5 * p.size if params.pairs_per_pano is None else np.full(len(p.size), params.pairs_per_pano)
    per_pano = np.where(pano_core, per_pano, 0).astype(np.int64)
    combos = p.size * (p.size - 1) // 2
    same = same_pairs(p, per_pano * f, purpose(seed, "same"), order_tag)
    short = pano_core & (per_pano > combos)
    stats.update(same_short=int(short.sum()), same_asked=int(per_pano.sum()),
                 same_possible=int(np.minimum(per_pano, combos).sum()),
                 same_lo=int(combos[short].min()) if short.any() else None,
                 same_hi=int(combos[short].max()) if short.any() else None)
    want = np.zeros((2, 2), np.int64)
    for s in range(2):
        want[s, SAME] = int(np.minimum(per_pano, combos)[pano_split == s].sum())
    drawn = [(same, SAME)]
    if params.max_translation is not None:
        pos = np.stack([np.asarray(views[c], np.float64)[p.first_row] for c in ("east_m", "north_m", "up_m")],
                       axis=1)
        per_x = 10 * p.size if params.cross_pairs_per_pano is None else np.full(len(p.size),
                                                                                 params.cross_pairs_per_pano)
        cross = cross_pairs(p, pos, pano_split, pano_core, per_x.astype(np.int64) * f, params.max_translation,
                            params.min_translation, purpose(seed, "cross"), order_tag, f)
        stats.update(cross.stats)
        drawn.append((cross, CROSS))
        del cross
    del same
    a = np.concatenate([d.a for d, _ in drawn])
    b = np.concatenate([d.b for d, _ in drawn])
    kind = np.concatenate([np.full(len(d.a), k, np.int8) for d, k in drawn])
    key = np.concatenate([d.ident for d, _ in drawn]).astype(np.uint64, copy=False)
    drawn.clear()  # what is left of the draws: ~23 bytes a candidate
    pano_of = np.repeat(np.arange(len(p.size), dtype=np.int32), p.size)
    split = pano_split[pano_of[a]]
    for s in range(2):
        want[s, CROSS] = int(np.sum((kind == CROSS) & (split == s)))  # candidates: cuts.mix_targets divides
    stats["want"] = want.tolist()
    rows = np.int32 if len(order) < 2 ** 31 else np.int64
    v1, v2 = order[a].astype(rows), order[b].astype(rows)
    test = sorted({scenes[i] for i in pano_scene[pano_core & (pano_split == 1)].tolist()})
    return Candidates(v1, v2, key, split, kind, np.zeros(len(key), np.int16), stats, test)
