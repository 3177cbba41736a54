"""Choosing view pairs: which views go together, and in which split. Pure functions on arrays.

A views table here is a mapping of column name -> numpy array (one row per view), with the
views.parquet columns. `unit_candidates` draws one unit's candidates (datagen.pairs.draw),
`select_pairs` runs the whole table as one unit and applies the cuts (datagen.pairs.cuts): the
pair stage runs the same functions over many units and gets the same pairs. Results never
depend on the order rows arrive in (every draw is keyed by ids), and are indices into the
table as given.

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

from datagen import DatagenError
from datagen.runtime import seeding
from datagen import geometry as geo
from datagen.pairs import keys as K
from datagen.pairs.cuts import apply_cuts, plan_cuts, stratum_counts
from datagen.pairs.draw import CROSS, SAME, cross_pairs, panoramas, same_pairs
from datagen.pairs.ids import ViewIds, from_numpy
from datagen.pairs.labels import overlap_codes, pair_angles, scene_ids, view_rotations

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


def mix_text(overlap_mix) -> str:
    """The overlap mix as the user gave it, for messages."""
    if isinstance(overlap_mix, str):
        return overlap_mix
    return ",".join(f"{k}={v:g}" for k, v in dict(overlap_mix).items())


@dataclass(frozen=True)
class PairParams:
    """The options that fix which pairs are drawn (checked by `pair_params`)."""
    max_translation: float | None = None
    min_translation: float | None = None
    pairs_per_pano: int | None = None
    cross_pairs_per_pano: int | None = None
    weights: tuple | None = None   # overlap-mix weights in OVERLAP_CLASSES order, None for natural
    mix: str = "natural"
    test_pairs: int = 1000
    seed: int = 0

    @property
    def factor(self) -> int:
        return 1 if self.weights is None else CANDIDATE_FACTOR

    @property
    def weight_map(self) -> dict | None:
        return None if self.weights is None else dict(zip(geo.OVERLAP_CLASSES, self.weights))


def pair_params(*, max_translation=None, min_translation=None, pairs_per_pano=None, cross_pairs_per_pano=None,
                overlap_mix="natural", test_pairs=1000, seed=0) -> PairParams:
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
    return PairParams(None if max_translation is None else float(max_translation),
                      None if min_translation is None else float(min_translation),
                      None if pairs_per_pano is None else int(pairs_per_pano),
                      None if cross_pairs_per_pano is None else int(cross_pairs_per_pano),
                      None if weights is None else tuple(weights[c] for c in geo.OVERLAP_CLASSES),
                      mix_text(overlap_mix), int(test_pairs), seeding.check_seed(seed))


# --- the split: which scenes are held out ---

def scene_rank_keys(scene_keys: np.ndarray, seed: int) -> np.ndarray:
    """Seeded rank of each scene (by its key): the held-out scenes are the n lowest."""
    return K.combine(K.purpose(seed, "test-scenes"), scene_keys)


def test_rule(scene_keys: np.ndarray, test_scenes, params: PairParams, notes: list[str]):
    """From every distinct scene key: ("none",), ("list", names) or ("rank", highest held-out rank)."""
    spec = parse_test_scenes(test_scenes)
    if isinstance(spec, list):
        known = np.isin(K.string_keys(spec), scene_keys)
        if not known.all():
            raise DatagenError(f"--test-scenes: unknown scene ids {[s for s, k in zip(spec, known) if not k][:5]}")
        if len(spec) == len(scene_keys):
            raise DatagenError("--test-scenes: every scene is held out; none is left for training")
        return ("list", spec)
    if params.test_pairs <= 0:
        return ("none",)
    if len(scene_keys) < 2:
        notes.append("only one scene: no test split (a scene cannot be in both splits)")
        return ("none",)
    frac = DEFAULT_TEST_SCENE_FRACTION if spec is None else spec
    n = min(len(scene_keys) - 1, max(1, int(round(frac * len(scene_keys)))))
    return ("rank", int(np.sort(scene_rank_keys(scene_keys, params.seed))[n - 1]))


def held_out(scenes: np.ndarray, rule, seed: int) -> np.ndarray:
    if rule[0] == "list":
        return np.isin(scenes, np.asarray(rule[1], dtype=str))
    if rule[0] == "rank":
        return scene_rank_keys(K.string_keys(scenes), seed) <= np.uint64(rule[1])
    return np.zeros(len(scenes), bool)


# --- one unit ---

@dataclass
class Candidates:
    """One unit's candidate pairs: rows into its views table, order key, split, kind, overlap class
    (int32/uint64/int8: ~23 bytes a pair)."""
    view1: np.ndarray
    view2: np.ndarray
    key: np.ndarray
    split: np.ndarray
    kind: np.ndarray
    cls: np.ndarray
    stats: dict = field(default_factory=dict)
    test_scenes: list = field(default_factory=list)   # held-out scenes of the core panoramas

    def take(self, idx: np.ndarray) -> "Candidates":
        return Candidates(*(None if getattr(self, f) is None else getattr(self, f)[idx]
                            for f in ("view1", "view2", "key", "split", "kind", "cls")), self.stats, self.test_scenes)


def unit_candidates(views: Mapping[str, np.ndarray], core: np.ndarray, params: PairParams, rule,
                    ids: ViewIds | None = None, classify: bool = True) -> Candidates:
    """The candidates of the core panoramas (views with core True) and the cross pairs they own.

    `ids`: the views' ids as numbers (datagen.pairs.ids; made from `views` when None). With
    classify False, `cls` is left None for the caller to fill (the pair stage takes it from the
    labels it computes anyway).
    """
    ids = from_numpy(views) if ids is None else ids
    p = panoramas(None, ids.view_rank, ids.pano_key)
    order = p.order
    if ids.duplicates:
        raise DatagenError("views: duplicate view_id")
    scene = ids.scene
    pano_scene = scene[p.first_row]
    if (scene[order] != np.repeat(pano_scene, p.size)).any():
        raise DatagenError("views: a panorama's views carry different scene ids")
    pano_split = held_out(ids.scenes, rule, params.seed).astype(np.int8)[pano_scene]
    pano_core = np.asarray(core, bool)[p.first_row]
    stats: dict = {"panos": int(pano_core.sum())}

    seed, f = params.seed, params.factor
    order_tag = K.purpose(seed, "order")
    per_pano = 5 * p.size if params.pairs_per_pano is None else np.full(len(p.size), params.pairs_per_pano)
    per_pano = np.where(pano_core, per_pano, 0).astype(np.int64)
    combos = p.size * (p.size - 1) // 2
    same = same_pairs(p, per_pano * f, K.purpose(seed, "same"), order_tag)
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
                            params.min_translation, K.purpose(seed, "cross"), order_tag, f)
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
        want[s, CROSS] = int(np.sum((kind == CROSS) & (split == s)))  # candidates: mix_targets divides
    stats["want"] = want.tolist()
    rows = np.int32 if len(order) < 2 ** 31 else np.int64
    v1, v2 = order[a].astype(rows), order[b].astype(rows)
    cls = overlap_codes(pair_angles(view_rotations(views), v1, v2)).astype(np.int8) if classify else None
    test = sorted(set(ids.scenes[pano_scene[pano_core & (pano_split == 1)]].tolist()))
    return Candidates(v1, v2, key, split, kind, cls, stats, test)


def cell_counts(c: Candidates) -> np.ndarray:
    """Candidates per (stratum, split, kind, class)."""
    return stratum_counts(c.key, c.split, c.kind, c.cls)


def mix_targets(stats: dict, params: PairParams) -> np.ndarray:
    """The pairs the mix aims at per (split, kind): the same-panorama pairs asked for, and the cross
    candidates over the candidate factor (divided once, after the units' counts are summed, so the
    partition into units never changes it)."""
    want = np.asarray(stats.get("want", np.zeros((2, 2))), np.int64).copy()
    want[:, CROSS] //= params.factor
    return want


def merge_stats(a: dict, b: dict) -> dict:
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


@dataclass
class Selection:
    """Chosen pairs: row indices into the views table as given, split (0 train, 1 test), order key.

    Rows are in their final order: train then test, each by order key.
    """
    view1: np.ndarray
    view2: np.ndarray
    split: np.ndarray
    test_scenes: list[str]
    notes: list[str] = field(default_factory=list)
    key: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.view1)


def select_pairs(views: Mapping[str, np.ndarray], *, max_translation=None, min_translation=None,
                 pairs_per_pano=None, cross_pairs_per_pano=None, overlap_mix="natural",
                 test_pairs: int = 1000, test_scenes=None, seed: int = 0) -> Selection:
    """Choose same- and cross-panorama pairs and their split, in memory; deterministic from `seed`.

    Defaults: pairs_per_pano = 5 x the panorama's view count (each view in ~10 pairs), at most
    every distinct pair; cross_pairs_per_pano = 10 x its view count: the cross pairs a panorama
    takes part in, spread evenly over its neighbours (so each view is in ~10 cross pairs too).
    """
    params = pair_params(max_translation=max_translation, min_translation=min_translation,
                         pairs_per_pano=pairs_per_pano, cross_pairs_per_pano=cross_pairs_per_pano,
                         overlap_mix=overlap_mix, test_pairs=test_pairs, seed=seed)
    notes: list[str] = []
    scenes = np.unique(scene_ids(views))
    rule = test_rule(K.string_keys(scenes), test_scenes, params, notes)
    c = unit_candidates(views, np.ones(len(views["view_id"]), bool), params, rule)
    keep = plan_cuts(cell_counts(c), mix_targets(c.stats, params), params.weight_map, params.test_pairs,
                     params.mix, notes, params.seed)
    idx = apply_cuts(c.key, c.split, c.kind, c.cls, keep, 0, params.seed)
    idx = idx[np.argsort(c.split[idx], kind="stable")]  # train then test, each in key order
    notes = notes + selection_notes(c.stats, keep, params, rule)
    return Selection(c.view1[idx], c.view2[idx], c.split[idx].astype(np.int8), c.test_scenes, notes, c.key[idx])
