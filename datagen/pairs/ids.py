"""A unit's string ids as numbers: what selection and labels need of view_id, pano_id and scene_id.

Selection groups views by panorama, orders them by view_id, hashes panorama ids and compares
scenes. Done on numbers made from the few distinct values (a unit has ~10x fewer panoramas than
views and far fewer scenes), this costs little per view. Both builders compare values as numpy
strings do (trailing NULs dropped), so the Arrow one (the pair stage) and the numpy one
(select_pairs in memory) give the same numbers and so the same pairs.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from datagen import DatagenError
from datagen.pairs.keys import string_keys
from datagen.pairs.labels import encode, scene_ids


@dataclass
class ViewIds:
    pano_key: np.ndarray    # uint64 per view: string_keys of its pano_id
    pano_code: np.ndarray   # per view: equal exactly for equal pano_id
    view_rank: np.ndarray   # per view: orders views as their view_id does; equal only for equal view_id
    scene: np.ndarray       # per view: index into `scenes` (its scene_id, or its pano_id where none)
    scenes: np.ndarray      # str: the distinct scene ids, sorted
    label_scene: np.ndarray  # per view: index into `scenes` of the scene its labels name

    @property
    def duplicates(self) -> bool:
        return len(self.view_rank) > 0 and int(self.view_rank.max()) + 1 < len(self.view_rank)


def from_numpy(views: Mapping[str, np.ndarray]) -> ViewIds:
    """From a views table of numpy columns (select_pairs)."""
    panos, pano_code = encode(np.asarray(views["pano_id"]).astype(str))
    _, view_rank = encode(np.asarray(views["view_id"]).astype(str))
    scenes, scene = encode(scene_ids(views))
    return ViewIds(string_keys(panos)[pano_code], pano_code, view_rank, scene, scenes, scene)


def _distinct(col) -> tuple[np.ndarray, np.ndarray, pa.Array, np.ndarray]:
    """(distinct values as numpy str, sorted; code of each element; the Arrow dictionary; its indices)."""
    d = pc.dictionary_encode(col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col)
    values, inv = encode(d.dictionary.to_numpy(zero_copy_only=False).astype(str))
    raw = d.indices.to_numpy()
    return values, inv.astype(np.int32)[raw], d.dictionary, raw


def from_arrow(table: pa.Table) -> ViewIds:
    """From the string columns of an Arrow table of views (the pair stage's units)."""
    for name in ("view_id", "pano_id"):
        nulls = table.column(name).null_count
        if nulls:
            raise DatagenError(f"views: {nulls} view(s) have no {name}")
    panos, pano_code, _, _ = _distinct(table.column("pano_id"))
    view_id = table.column("view_id")
    if pc.any(pc.ends_with(view_id, "\x00")).as_py():  # numpy drops trailing NULs: compare as it does
        _, view_rank = encode(view_id.to_numpy(zero_copy_only=False).astype(str))
    else:  # Arrow orders strings by their UTF-8 bytes, which is numpy's order of code points
        view_rank = pc.rank(view_id, sort_keys="ascending", tiebreaker="dense").to_numpy().astype(np.int32) - 1
    if "scene_id" in table.column_names:
        values, code, raw, raw_code = _distinct(pc.fill_null(table.column("scene_id"), ""))
        # a scene is missing (-> pano_id) for selection where its str is empty, for the labels where
        # the stored value is (the two differ only for ids of NULs alone)
        k = len(values)
        sel = np.where((values == "")[code], k + pano_code, code)  # into values, then panos
        lab = np.where(pc.equal(raw, "").to_numpy(zero_copy_only=False)[raw_code], k + pano_code, code)
        used = np.zeros(k + len(panos), bool)
        used[sel] = used[lab] = True
        used = np.flatnonzero(used)
        pool, inv = encode(np.r_[values, panos][used])  # only the pano ids that stand in for a scene
        scene, label_scene = (inv[np.searchsorted(used, x)].astype(np.int32) for x in (sel, lab))
        return ViewIds(string_keys(panos)[pano_code], pano_code, view_rank, scene, pool, label_scene)
    return ViewIds(string_keys(panos)[pano_code], pano_code, view_rank, pano_code, panos, pano_code)
