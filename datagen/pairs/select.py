"""Choosing view pairs: which views go together, and in which split. Pure functions on arrays.

A views table here is a mapping of column name -> numpy array (one row per view), with the
views.parquet columns. Selection sorts rows by (pano_id, view_id) first, so the result never
depends on the order rows arrive in, and returns indices into the table as given.

Pairs come in two kinds: within one panorama (pure rotation) and across two panoramas whose
positions lie within [min_translation, max_translation] metres (rotation plus translation).
Scenes are split before pairing, so no panorama and no scene is in both splits and no cross
pair straddles them. The overlap mix classifies candidates with the labels' own functions
(datagen.pairs.labels), so a pair is mixed as the class it is labelled with.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
from scipy.spatial import cKDTree

from datagen import DatagenError, seeding
from datagen import geometry as geo
from datagen.pairs.labels import encode, overlap_codes, pair_angles, scene_ids, view_rotations

DEFAULT_TEST_SCENE_FRACTION = 0.1
CANDIDATE_FACTOR = 6  # candidates drawn per wanted pair when the overlap mix is not natural


def stream(seed: int, tag: str) -> np.random.Generator:
    """An independent stream per purpose, so changing one step never shifts another's draws."""
    return seeding.generator(seed, seeding.tag_key(tag))


# --- options ---

def parse_overlap_mix(mix: str | Mapping[str, float] | None) -> dict[str, float] | None:
    """None for 'natural'; otherwise weights {large, small, none} summing to 1."""
    if mix is None or (isinstance(mix, str) and mix.strip() in ("", "natural")):
        return None
    if isinstance(mix, str) and mix.strip() == "balanced":
        return {c: 1.0 / 3.0 for c in geo.OVERLAP_CLASSES}
    if isinstance(mix, str):
        weights: dict[str, float] = {}
        for part in mix.split(","):
            name, eq, value = part.partition("=")
            name = name.strip()
            if not eq or name not in geo.OVERLAP_CLASSES:
                raise DatagenError(f"--overlap-mix {mix!r}: expected natural, balanced or "
                                   f"large=W,small=W,none=W (got {part.strip()!r})")
            if name in weights:
                raise DatagenError(f"--overlap-mix {mix!r}: {name} given twice")
            try:
                weights[name] = float(value)
            except ValueError:
                raise DatagenError(f"--overlap-mix {mix!r}: {name}={value.strip()!r} is not a number") from None
    else:
        weights = {str(k): float(v) for k, v in dict(mix).items()}
        bad = set(weights) - set(geo.OVERLAP_CLASSES)
        if bad:
            raise DatagenError(f"overlap mix: unknown classes {sorted(bad)}")
    if any(not math.isfinite(w) or w < 0 for w in weights.values()):
        raise DatagenError(f"--overlap-mix {mix!r}: weights must be finite and >= 0")
    total = sum(weights.values())
    if total <= 0:
        raise DatagenError(f"--overlap-mix {mix!r}: at least one weight must be > 0")
    return {c: weights.get(c, 0.0) / total for c in geo.OVERLAP_CLASSES}


def parse_test_scenes(test_scenes) -> float | list[str] | None:
    """A fraction in (0, 1), a list of scene ids, or None (the default fraction)."""
    if test_scenes is None or (isinstance(test_scenes, str) and not test_scenes.strip()):
        return None
    if isinstance(test_scenes, (list, tuple, set)):
        return sorted(str(s) for s in test_scenes)
    if isinstance(test_scenes, (int, float)) and not isinstance(test_scenes, bool):
        f = float(test_scenes)
    else:
        text = str(test_scenes).strip()
        try:
            f = float(text)
        except ValueError:
            return sorted({s.strip() for s in text.split(",") if s.strip()})
    if not 0.0 < f < 1.0:
        raise DatagenError(f"--test-scenes {test_scenes!r}: a fraction must lie in (0, 1); "
                           "or give a comma-separated list of scene ids")
    return f


@dataclass
class Selection:
    """Chosen pairs: row indices into the views table as given, and their split (0 train, 1 test)."""
    view1: np.ndarray
    view2: np.ndarray
    split: np.ndarray
    test_scenes: list[str]
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.view1)


def _rank_in_group(groups: np.ndarray) -> np.ndarray:
    """Position of each element among the earlier elements of its group (order kept)."""
    order = np.argsort(groups, kind="stable")
    g = groups[order]
    first = np.r_[0, np.flatnonzero(g[1:] != g[:-1]) + 1] if len(g) else np.zeros(0, np.int64)
    starts = np.repeat(first, np.diff(np.r_[first, len(g)]))
    rank = np.empty(len(g), np.int64)
    rank[order] = np.arange(len(g)) - starts
    return rank


def _unique_pairs(g, a, b, need, n_views):
    """Drop pairs already seen (either order) and keep at most need[g] per group, order kept."""
    key = np.minimum(a, b).astype(np.int64) * n_views + np.maximum(a, b)
    _, first = np.unique(key, return_index=True)
    keep = np.sort(first)
    g, a, b = g[keep], a[keep], b[keep]
    keep = _rank_in_group(g) < need[g]
    return g[keep], a[keep], b[keep]


def _draw_until(need: np.ndarray, draw, n_views: int, rng, rounds: int = 12):
    """Repeatedly draw candidate pairs per group until each group has need[g] distinct pairs.

    A pair (either order) can only come from one group (groups are panoramas or panorama pairs),
    so groups that are complete are set aside and later rounds only re-check the short ones.
    """
    G = len(need)
    finished = need <= 0
    done: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    g = a = b = np.zeros(0, np.int64)
    for _ in range(rounds):
        short = np.where(finished, 0, need - np.bincount(g, minlength=G))
        if not (short > 0).any():
            break
        extra = np.where(short > 0, np.ceil(short * 1.3).astype(np.int64) + 2, 0)
        gn = np.repeat(np.arange(G), extra)
        an, bn = draw(gn, rng)
        g, a, b = _unique_pairs(np.r_[g, gn], np.r_[a, an], np.r_[b, bn], need, n_views)
        full = np.bincount(g, minlength=G) >= need
        finished |= full
        move = full[g]
        done.append((g[move], a[move], b[move]))
        g, a, b = g[~move], a[~move], b[~move]
    done.append((g, a, b))
    g, a, b = (np.concatenate(x) for x in zip(*done))
    order = np.argsort(g, kind="stable")
    return g[order], a[order], b[order]


def _within_pano(start: np.ndarray, size: np.ndarray, target: np.ndarray, n_views: int, rng):
    """`target[p]` distinct pairs of two distinct views of panorama p (views start[p]..+size[p])."""
    combos = size * (size - 1) // 2
    target = np.minimum(target, combos)
    dense = target * 2 >= combos  # near-exhaustive: enumerate and permute instead of rejection
    out_g, out_a, out_b = [], [], []
    for k in np.unique(size[dense & (target > 0)]):
        panos = np.flatnonzero(dense & (size == k) & (target > 0))
        ia, ib = np.triu_indices(int(k), 1)
        perm = np.argsort(rng.random((len(panos), len(ia))), axis=1)  # each row: combos in random order
        take = np.arange(len(ia))[None, :] < target[panos][:, None]
        pp = np.nonzero(take)[0]
        cc = perm[take]
        swap = rng.random(len(pp)) < 0.5
        a = start[panos][pp] + np.where(swap, ib[cc], ia[cc])
        b = start[panos][pp] + np.where(swap, ia[cc], ib[cc])
        out_g.append(panos[pp]); out_a.append(a); out_b.append(b)

    def draw(g, rng):
        k = size[g]
        a = np.floor(rng.random(len(g)) * k).astype(np.int64)
        b = np.floor(rng.random(len(g)) * (k - 1)).astype(np.int64)
        b += b >= a
        return start[g] + a, start[g] + b

    sparse_need = np.where(dense, 0, target)
    g, a, b = _draw_until(sparse_need, draw, n_views, rng)
    out_g.append(g); out_a.append(a); out_b.append(b)
    g, a, b = (np.concatenate(x) for x in (out_g, out_a, out_b))
    order = np.argsort(g, kind="stable")
    return a[order], b[order]


@dataclass
class CrossPlan:
    """What the cross-panorama draw could do: neighbour count and its shortfall against the ask."""
    edges: int        # panorama pairs within range (same split)
    short_edges: int  # those with fewer distinct view pairs than their share
    asked: float      # view pairs asked for over all edges (before rounding), per candidate factor 1
    possible: float   # the same, capped at each edge's distinct view pairs


def _cross_pano(pos: np.ndarray, group_split: np.ndarray, start, size, per_pano, max_t, min_t, n_views, rng,
                factor: int = 1):
    """Pairs of views from two panoramas within [min_t, max_t] metres of each other, same split.

    Each neighbouring panorama pair (p, q) gets per_pano/2 * (1/deg p + 1/deg q) view pairs
    (stochastically rounded), so a panorama takes part in ~per_pano cross pairs however many
    neighbours it has; view 1 comes from p or q at random. `per_pano` already holds the candidate
    `factor`; the CrossPlan reports the ask without it.
    """
    tree = cKDTree(pos)
    e = tree.query_pairs(r=float(max_t), output_type="ndarray").astype(np.int64)
    if len(e):
        e = np.sort(e, axis=1)
        e = e[np.lexsort((e[:, 1], e[:, 0]))]  # canonical order: never depends on the tree's
        d = np.linalg.norm(pos[e[:, 1]] - pos[e[:, 0]], axis=1)
        ok = (group_split[e[:, 0]] == group_split[e[:, 1]]) & (d <= max_t)
        if min_t:
            ok &= d >= min_t
        e = e[ok]
    P = len(pos)
    deg = np.bincount(e.ravel(), minlength=P).astype(np.float64)
    p, q = e[:, 0], e[:, 1]
    want = 0.5 * (per_pano[p] / np.maximum(deg[p], 1) + per_pano[q] / np.maximum(deg[q], 1))
    need = np.floor(want + rng.random(len(e))).astype(np.int64)
    cap = size[p] * size[q]
    need = np.minimum(need, cap)
    base = want / factor
    plan = CrossPlan(int(len(e)), int(np.sum(base > cap)), float(base.sum()), float(np.minimum(base, cap).sum()))

    def draw(g, rng):
        a = start[p[g]] + np.floor(rng.random(len(g)) * size[p[g]]).astype(np.int64)
        b = start[q[g]] + np.floor(rng.random(len(g)) * size[q[g]]).astype(np.int64)
        swap = rng.random(len(g)) < 0.5
        return np.where(swap, b, a), np.where(swap, a, b)

    _, a, b = _draw_until(need, draw, n_views, rng, rounds=6)
    return a, b, plan


def mix_text(overlap_mix) -> str:
    """The overlap mix as the user gave it, for messages."""
    if isinstance(overlap_mix, str):
        return overlap_mix
    return ",".join(f"{k}={v:g}" for k, v in dict(overlap_mix).items())


def _apply_mix(a, b, R, weights, total, rng, *, kind: str, mix: str, notes: list[str]):
    """Keep pairs so that the overlap classes come out in the shares `weights` (uniform within class).

    A weighted class with no candidate at all is an error (the mix cannot hold, and scaling every
    class down to its zero would keep nothing); a class with too few scales all classes down, noted.
    """
    cls = overlap_codes(pair_angles(R, a, b))
    w = np.array([weights[c] for c in geo.OVERLAP_CLASSES])
    avail = np.bincount(cls, minlength=3)
    empty = [k for k in range(3) if w[k] > 0 and avail[k] == 0]
    if total > 0 and empty:
        drawn = ", ".join(f"{c} {n}" for c, n in zip(geo.OVERLAP_CLASSES, avail.tolist()))
        c = geo.OVERLAP_CLASSES[empty[0]]
        raise DatagenError(f"--overlap-mix {mix}: no {kind} candidate pair is in the {c!r} class "
                           f"(candidates: {drawn}); give {c} weight 0 (e.g. {c}=0) or render other views")
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = min(1.0, float(np.min(np.where(w > 0, avail / (total * w), np.inf))))
    quota = np.floor(total * w * scale + 1e-9).astype(np.int64)
    if weights and np.allclose(w[w > 0], w[w > 0][0]):
        quota[w > 0] = quota[w > 0].min()  # equal weights: exactly equal shares
    if scale < 1.0:
        k = int(np.argmin(np.where(w > 0, avail / np.maximum(w, 1e-300), np.inf)))
        notes.append(f"--overlap-mix {mix}: {int(quota.sum())} {kind} pairs of {total} asked: only "
                     f"{int(avail[k])} {kind} candidates are {geo.OVERLAP_CLASSES[k]!r}, so every class "
                     "is scaled down to keep the shares")
    keys = rng.random(len(a))
    keep = np.zeros(len(a), bool)
    for c in range(3):
        idx = np.flatnonzero(cls == c)
        keep[idx[np.argsort(keys[idx], kind="stable")[:quota[c]]]] = True
    return a[keep], b[keep]


def _choose_test_scenes(scenes: np.ndarray, test_scenes, test_pairs: int, seed: int, notes: list[str]) -> list[str]:
    uniq = encode(scenes)[0]
    spec = parse_test_scenes(test_scenes)
    if isinstance(spec, list):
        unknown = sorted(set(spec) - set(uniq.tolist()))
        if unknown:
            raise DatagenError(f"--test-scenes: unknown scene ids {unknown[:5]}")
        if len(spec) == len(uniq):
            raise DatagenError("--test-scenes: every scene is held out; none is left for training")
        return spec
    if test_pairs <= 0:
        return []
    if len(uniq) < 2:
        notes.append("only one scene: no test split (a scene cannot be in both splits)")
        return []
    frac = DEFAULT_TEST_SCENE_FRACTION if spec is None else spec
    n = min(len(uniq) - 1, max(1, int(round(frac * len(uniq)))))
    perm = stream(seed, "test-scenes").permutation(len(uniq))
    return sorted(uniq[perm[:n]].tolist())


def select_pairs(views: Mapping[str, np.ndarray], *, max_translation=None, min_translation=None,
                 pairs_per_pano=None, cross_pairs_per_pano=None, overlap_mix="natural",
                 test_pairs: int = 1000, test_scenes=None, seed: int = 0) -> Selection:
    """Choose same- and cross-panorama pairs and their split; deterministic from `seed`.

    Defaults: pairs_per_pano = 5 x the panorama's view count (each view in ~10 pairs), at most
    every distinct pair; cross_pairs_per_pano = 10 x its view count: the cross pairs a panorama
    takes part in, spread evenly over its neighbours (so each view is in ~10 cross pairs too).
    """
    weights = parse_overlap_mix(overlap_mix)
    if max_translation is not None and not (math.isfinite(max_translation) and max_translation > 0):
        raise DatagenError(f"--max-translation must be > 0 (got {max_translation})")
    if min_translation is not None:
        if max_translation is None:
            raise DatagenError("--min-translation needs --max-translation")
        if not (0 <= min_translation <= max_translation):
            raise DatagenError(f"--min-translation {min_translation} must lie in [0, max-translation]")
    for name, v in (("--pairs-per-pano", pairs_per_pano), ("--cross-pairs-per-pano", cross_pairs_per_pano),
                    ("--test-pairs", test_pairs)):
        if v is not None and int(v) < 0:
            raise DatagenError(f"{name} must be >= 0 (got {v})")
    notes: list[str] = []
    n = len(views["view_id"])
    view_id = np.asarray(views["view_id"]).astype(str)
    pano_raw = np.asarray(views["pano_id"]).astype(str)
    view_u, view_code = encode(view_id)
    if len(view_u) != n:
        raise DatagenError("views: duplicate view_id")
    # canonical order: by pano, then view id
    pano_u, pano_code = encode(pano_raw)
    order = np.lexsort((view_code, pano_code))
    inv_code = pano_code[order]
    P = len(pano_u)
    size = np.bincount(inv_code, minlength=P).astype(np.int64)
    start = np.r_[0, np.cumsum(size)[:-1]].astype(np.int64)
    first_row = order[start]

    scenes = scene_ids(views)
    pano_scene = scenes[first_row]
    test_list = _choose_test_scenes(pano_scene, test_scenes, int(test_pairs), seed, notes)
    pano_split = np.isin(pano_scene, np.asarray(test_list, dtype=str)).astype(np.int8)
    # a panorama whose views disagree on the scene would straddle: refuse
    if (scenes[order] != np.repeat(pano_scene, size)).any():
        raise DatagenError("views: a panorama's views carry different scene ids")

    def col(name):
        return np.asarray(views[name], dtype=np.float64)[order]

    R = view_rotations(views)[order]

    rng_same = stream(seed, "same")
    rng_cross = stream(seed, "cross")
    rng_mix = stream(seed, "mix")
    per_pano = 5 * size if pairs_per_pano is None else np.full(P, int(pairs_per_pano), np.int64)
    combos = size * (size - 1) // 2  # distinct pairs of two views of one panorama
    factor = 1 if weights is None else CANDIDATE_FACTOR
    mix = mix_text(overlap_mix)
    a, b = _within_pano(start, size, per_pano * factor, n, rng_same)
    if weights is not None:
        want = int(np.minimum(per_pano, combos).sum())
        a, b = _apply_mix(a, b, R, weights, want, rng_mix, kind="same-panorama", mix=mix, notes=notes)
    short = per_pano > combos
    if pairs_per_pano is not None and short.any():  # asked for more than there are: say so
        lo, hi = int(combos[short].min()), int(combos[short].max())
        notes.append(f"--pairs-per-pano {int(pairs_per_pano)}: {int(short.sum())} of {P} panorama(s) have "
                     f"fewer distinct view pairs (k views: k(k-1)/2 = {lo}{f'..{hi}' if hi > lo else ''}): "
                     f"{int(np.minimum(per_pano, combos).sum())} same-panorama pairs possible of "
                     f"{int(per_pano.sum())} asked, {len(a)} drawn")
    kinds = [(a, b)]

    if max_translation is not None:
        pos = np.stack([col("east_m"), col("north_m"), col("up_m")], axis=1)[start]
        per_pano_x = 10 * size if cross_pairs_per_pano is None else np.full(P, int(cross_pairs_per_pano), np.int64)
        ca, cb, plan = _cross_pano(pos, pano_split, start, size, per_pano_x * factor,
                                   float(max_translation), min_translation, n, rng_cross, factor)
        if weights is not None and len(ca):
            want = int(len(ca) // factor)
            ca, cb = _apply_mix(ca, cb, R, weights, want, rng_mix, kind="cross-panorama", mix=mix, notes=notes)
        if cross_pairs_per_pano is not None and plan.short_edges:
            notes.append(f"--cross-pairs-per-pano {int(cross_pairs_per_pano)}: {plan.short_edges} of "
                         f"{plan.edges} neighbouring panorama pair(s) have fewer distinct view pairs than "
                         f"their share: about {plan.possible:.0f} cross pairs possible of {plan.asked:.0f} "
                         f"asked, {len(ca)} drawn")
        if plan.edges == 0:
            notes.append(f"no two panoramas lie within {max_translation} m of each other: no cross pairs")
        kinds.append((ca, cb))
    a = np.concatenate([k[0] for k in kinds])
    b = np.concatenate([k[1] for k in kinds])
    split = pano_split[inv_code[a]]

    # test split: a random subset of the held-out scenes' pairs
    test_idx = np.flatnonzero(split == 1)
    if test_list and len(test_idx) < test_pairs:
        notes.append(f"held-out scenes give only {len(test_idx)} test pairs (asked for {test_pairs})")
    keep = split == 0
    if len(test_idx):
        pick = stream(seed, "test-subset").permutation(len(test_idx))[: int(test_pairs)]
        keep[test_idx[np.sort(pick)]] = True
    a, b, split = a[keep], b[keep], split[keep]
    return Selection(order[a], order[b], split.astype(np.int8), test_list, notes)
