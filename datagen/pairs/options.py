"""The pairing options: parsed and checked once, before anything is read, into PairParams.

PairParams holds what fixes which pairs are drawn (translation limits, pairs per panorama, the
overlap mix as weights, --test-pairs, the seed); --test-scenes is parsed here too, and turned into
the held-out scenes by datagen.pairs.split once the scenes are known. Bad values are one-line
DatagenErrors naming the option.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

from datagen import DatagenError
from datagen import geometry as geo
from datagen.runtime import seeding

CANDIDATE_FACTOR = 6  # candidates drawn per wanted pair when the overlap mix is not natural
STORES = ("shards", "index")
STORE_DEFAULT = {"store": "shards"}  # params record the store only when it is not the default


def parse_angle_mix(mix) -> int:
    """The number of angle bins of an angle-balanced mix 'angle:W' (W degrees dividing 180); 0 for any other mix."""
    if not (isinstance(mix, str) and mix.strip().startswith("angle:")):
        return 0
    width = mix.strip()[len("angle:"):]
    try:
        w = float(width)
    except ValueError:
        w = math.nan
    if not (math.isfinite(w) and 0 < w <= 180 and w == int(w) and 180 % int(w) == 0):
        raise DatagenError(f"--overlap-mix {mix!r}: angle:W takes a bin width W in whole degrees that divides 180 "
                           "(e.g. angle:10, angle:1)")
    return 180 // int(w)


def named_numbers(text: str, option: str, names, expected: str) -> dict[str, float]:
    """'a=1,b=2' -> {'a': 1.0, 'b': 2.0}, each name one of `names` and given once, each value a
    number; anything else is one line naming the option, the text and what it expects."""
    out: dict[str, float] = {}
    for part in text.split(","):
        name, eq, value = part.partition("=")
        name = name.strip()
        if not eq or name not in names:
            raise DatagenError(f"{option} {text!r}: expected {expected} (got {part.strip()!r})")
        if name in out:
            raise DatagenError(f"{option} {text!r}: {name} given twice")
        try:
            out[name] = float(value)
        except ValueError:
            raise DatagenError(f"{option} {text!r}: {name}={value.strip()!r} is not a number") from None
    return out


def parse_overlap_mix(mix: str | Mapping[str, float] | None) -> dict[str, float] | None:
    """None for 'natural' and the angle-balanced mixes (no class weights: parse_angle_mix); otherwise
    weights {large, small, none} summing to 1."""
    if mix is None or (isinstance(mix, str) and mix.strip() in ("", "natural")) or parse_angle_mix(mix):
        return None
    if isinstance(mix, str) and mix.strip() == "balanced":
        return {c: 1.0 / 3.0 for c in geo.OVERLAP_CLASSES}
    if isinstance(mix, str):
        weights = named_numbers(mix, "--overlap-mix", geo.OVERLAP_CLASSES,
                                "natural, balanced, angle:W or large=W,small=W,none=W")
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
    thresholds: tuple | None = None  # (large, none) with --overlap-by fraction; None: the angle rule
    angle_bins: int = 0  # --overlap-mix angle:W: 180 / W bins of the geodesic angle, the cuts' class; 0: overlap class

    @property
    def classes(self) -> int:
        """The cuts' class dimension: the angle bins of an angle-balanced mix, else the 3 overlap classes."""
        return self.angle_bins or len(geo.OVERLAP_CLASSES)

    @property
    def factor(self) -> int:
        return 1 if self.weights is None and not self.angle_bins else CANDIDATE_FACTOR

    @property
    def weight_map(self) -> dict | None:
        return None if self.weights is None else dict(zip(geo.OVERLAP_CLASSES, self.weights))


def pair_params(*, max_translation=None, min_translation=None, pairs_per_pano=None, cross_pairs_per_pano=None,
                overlap_mix="natural", overlap_by="angle", overlap_thresholds=None, test_pairs=1000,
                seed=0) -> PairParams:
    weights = parse_overlap_mix(overlap_mix)
    thresholds = overlap_rule(overlap_by, overlap_thresholds)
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
                      mix_text(overlap_mix), int(test_pairs), seeding.check_seed(seed), thresholds,
                      parse_angle_mix(overlap_mix))


OVERLAP_BY = ("angle", "fraction")
# large if min(overlap12, overlap21) >= large, none if max(overlap12, overlap21) <= none, else small.
# The defaults give the angle rule's classes for the paper's cameras (90 degrees, square, level,
# pinhole) turned by yaw alone: overlap12 = (1 - tan(yaw - 45 deg)) / 2, 0.5 at 45 deg, 0 at 90 deg.
THRESHOLDS_DEFAULT = {"large": 0.5, "none": 0.0}


def parse_thresholds(text) -> tuple[float, float]:
    """(large, none) from 'large=T,none=T' (either may be left out: its default), 0 <= none < large <= 1."""
    if text is None or (isinstance(text, str) and not text.strip()):
        return THRESHOLDS_DEFAULT["large"], THRESHOLDS_DEFAULT["none"]
    if isinstance(text, Mapping):
        bad = set(text) - set(THRESHOLDS_DEFAULT)
        if bad:
            raise DatagenError(f"--overlap-thresholds: unknown class(es) {sorted(bad)}; expected large, none")
        try:
            given = {str(k): float(v) for k, v in text.items()}
        except (TypeError, ValueError):
            raise DatagenError(f"--overlap-thresholds {text!r}: a threshold is not a number") from None
    else:
        given = named_numbers(str(text), "--overlap-thresholds", THRESHOLDS_DEFAULT, "large=T,none=T")
    large, none = (given.get(c, THRESHOLDS_DEFAULT[c]) for c in ("large", "none"))
    if not (math.isfinite(large) and math.isfinite(none) and 0.0 <= none < large <= 1.0):
        raise DatagenError(f"--overlap-thresholds {text!r}: need 0 <= none < large <= 1 (got large={large:g}, "
                           f"none={none:g})")
    return large, none


def overlap_rule(overlap_by, overlap_thresholds) -> tuple | None:
    """--overlap-by and --overlap-thresholds: (large, none) for the fraction rule, None for the angle rule."""
    if overlap_by not in OVERLAP_BY:
        raise DatagenError(f"--overlap-by {overlap_by!r}: expected one of {', '.join(OVERLAP_BY)}")
    if overlap_by == "angle":
        if overlap_thresholds is not None and str(overlap_thresholds).strip():
            raise DatagenError("--overlap-thresholds needs --overlap-by fraction (the angle rule's are "
                               f"{geo.LARGE_MAX_DEG:g} and {geo.SMALL_MAX_DEG:g} degrees)")
        return None
    return parse_thresholds(overlap_thresholds)


def check_output_options(shard_size, store) -> None:
    """The options that fix where the pairs go, not which: --shard-size and --store."""
    if int(shard_size) < 1:
        raise DatagenError(f"--shard-size must be >= 1 (got {shard_size})")
    if store not in STORES:
        raise DatagenError(f"--store {store!r}: expected one of {', '.join(STORES)}")
