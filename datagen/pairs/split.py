"""The split: which scenes are held out for the test split, decided before any pair is drawn.

A view's scene is its scene_id, or its pano_id where the catalog gave none. The driver sees every
distinct scene's key (the scan) and fixes the rule (`test_rule`): the scenes --test-scenes lists,
or the n with the smallest seeded hash of their id; each unit then splits its own panoramas by the
rule (`held_out`), so no scene and no panorama is in both splits and no cross pair straddles them,
whichever unit draws it.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from datagen import DatagenError
from datagen.pairs.options import PairParams, parse_test_scenes
from datagen.runtime.seeding import combine, purpose, string_keys

DEFAULT_TEST_SCENE_FRACTION = 0.1


def view_scenes(table: pa.Table) -> pa.Array:
    """Each view's scene id: scene_id, or its pano_id where that is missing (null or empty)."""
    pano = table.column("pano_id").combine_chunks()
    if "scene_id" not in table.column_names:
        return pano
    scene = table.column("scene_id").combine_chunks()
    if pa.types.is_null(scene.type):
        return pano
    return pc.if_else(pc.fill_null(pc.equal(scene, ""), True), pano, scene)


def scene_keys(table: pa.Table) -> np.ndarray:
    """The keys of the distinct scenes of a views table (sorted)."""
    return np.unique(string_keys(pc.unique(view_scenes(table)).to_pylist()))


def scene_rank_keys(keys: np.ndarray, seed: int) -> np.ndarray:
    """Seeded rank of each scene (by its key): the held-out scenes are the n lowest."""
    return combine(purpose(seed, "test-scenes"), keys)


def test_rule(keys: np.ndarray, test_scenes, params: PairParams, notes: list[str]):
    """From every distinct scene key: ("none",), ("list", names) or ("rank", highest held-out rank)."""
    spec = parse_test_scenes(test_scenes)
    if isinstance(spec, list):
        known = np.isin(string_keys(spec), keys)
        if not known.all():
            raise DatagenError(f"--test-scenes: unknown scene ids {[s for s, k in zip(spec, known) if not k][:5]}")
        if len(spec) == len(keys):
            raise DatagenError("--test-scenes: every scene is held out; none is left for training")
        return ("list", spec)
    if params.test_pairs <= 0:
        return ("none",)
    if len(keys) < 2:
        notes.append("only one scene: no test split (a scene cannot be in both splits)")
        return ("none",)
    frac = DEFAULT_TEST_SCENE_FRACTION if spec is None else spec
    n = min(len(keys) - 1, max(1, int(round(frac * len(keys)))))
    return ("rank", int(np.sort(scene_rank_keys(keys, params.seed))[n - 1]))


def held_out(scenes: Sequence[str], rule, seed: int) -> np.ndarray:
    """Whether each scene (by id) is held out under the rule."""
    if rule[0] == "list":
        wanted = set(rule[1])
        return np.array([s in wanted for s in scenes], bool)
    if rule[0] == "rank":
        return scene_rank_keys(string_keys(scenes), seed) <= np.uint64(rule[1])
    return np.zeros(len(scenes), bool)
