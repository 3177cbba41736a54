"""The rows a draw unit writes: each candidate's label columns and the internal ones, as Arrow.

A unit labels its candidates a window at a time (LABEL_ROWS), so label rows (~390 bytes a pair)
never all exist at once: what it holds for every candidate is the compact form
(select.Candidates, ~23 bytes). What is per view (rotations, positions, the id columns) is made
once per unit. Types are those of pairs.parquet (labels.LABEL_COLUMNS, no pair_id/shard/index),
then the internal columns.
"""
from __future__ import annotations

import numpy as np
import pyarrow as pa

from datagen import DatagenError
from datagen import geometry as geo
from datagen.pairs.ids import ViewIds
from datagen.pairs.labels import LABEL_COLUMNS, numeric_labels, overlap_codes, view_positions, view_rotations
from datagen.pairs.select import Candidates
from datagen.shards.index import CRC_COLUMNS
from datagen.shards.layout import SPLITS

INTERNAL = ("_key", "_split", "_kind", "_cls", "_src1", "_off1", "_size1", "_src2", "_off2", "_size2")
# Labeller.batch's, in order: the labels, the views' crc32 (pairs.parquet columns), the internal ones
CANDIDATE_COLUMNS = (*(n for n in LABEL_COLUMNS if n != "pair_id"), *CRC_COLUMNS, *INTERNAL)
LABEL_ROWS = 16384  # candidates labelled at once
# the numeric view columns labels and selection read (the string ones stay Arrow)
NUMERIC_VIEW_COLUMNS = ("yaw_deg", "pitch_deg", "roll_deg", "world_yaw_deg", "east_m", "north_m", "up_m")


def take_str(values, rows: np.ndarray) -> pa.Array:
    return pa.array(values, pa.string()).take(pa.array(rows))


def list_column(v: np.ndarray) -> pa.Array:
    flat = np.ascontiguousarray(v, dtype=np.float64)
    offsets = np.arange(0, flat.size + 1, max(1, flat.shape[1]), dtype=np.int32)[:len(flat) + 1]
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat.reshape(-1)))


class Labeller:
    """Label rows for windows of one unit's candidates, from its views (Arrow table + numpy columns)."""

    def __init__(self, table: pa.Table, views: dict, ids: ViewIds):
        self.views, self.ids = views, ids
        self.rot = view_rotations(views)
        self.enu = view_positions(views)
        self.col = {n: table.column(n).combine_chunks() for n in ("view_id", "pano_id", "shard")}
        self.scenes = pa.array(ids.scenes, pa.string())
        self.off, self.size = (table.column(n).to_numpy().astype(np.int64) for n in ("offset", "size"))
        crc = table.column("crc32")
        if crc.null_count:
            raise DatagenError(f"views.parquet: {crc.null_count} view(s) have no crc32; rerun datagen render")
        self.crc = crc.to_numpy().astype(np.int64)

    def batch(self, c: Candidates, lo: int, hi: int) -> pa.RecordBatch:
        """Rows lo..hi of the candidates; their overlap class also goes into c.cls."""
        v1, v2 = c.view1[lo:hi], c.view2[lo:hi]
        num = numeric_labels(self.views, v1, v2, self.rot, self.ids.pano_code, self.enu)
        cls = overlap_codes(num["angle_deg"]).astype(np.int8)
        c.cls[lo:hi] = cls
        split, kind = c.split[lo:hi], c.kind[lo:hi]
        r1, r2 = pa.array(v1), pa.array(v2)
        scene = self.ids.label_scene
        strings = {"view1": (self.col["view_id"], r1), "view2": (self.col["view_id"], r2),
                   "pano1": (self.col["pano_id"], r1), "pano2": (self.col["pano_id"], r2),
                   "scene1": (self.scenes, pa.array(scene.take(v1))), "scene2": (self.scenes, pa.array(scene.take(v2)))}
        out = {}
        for name in LABEL_COLUMNS:
            if name == "pair_id":
                continue
            if name in strings:
                src, rows = strings[name]
                out[name] = src.take(rows)
            elif name == "split":
                out[name] = take_str(np.array(SPLITS), split.astype(np.int64))
            elif name == "overlap":
                out[name] = take_str(np.array(geo.OVERLAP_CLASSES), cls.astype(np.int64))
            elif name in ("rotation", "translation"):
                out[name] = list_column(num[name])
            elif num[name].dtype.kind in "iu":
                out[name] = pa.array(num[name].astype(np.int64, copy=False))
            else:
                out[name] = pa.array(num[name].astype(np.float64, copy=False))
        for name, rows in zip(CRC_COLUMNS, (v1, v2)):
            out[name] = pa.array(self.crc.take(rows))
        out["_key"] = pa.array(c.key[lo:hi], pa.uint64())
        out["_split"], out["_kind"], out["_cls"] = (pa.array(x.astype(np.int8)) for x in (split, kind, cls))
        for j, rows in (("1", v1), ("2", v2)):
            out[f"_src{j}"] = self.col["shard"].take(pa.array(rows))
            out[f"_off{j}"] = pa.array(self.off.take(rows))
            out[f"_size{j}"] = pa.array(self.size.take(rows))
        return pa.RecordBatch.from_pydict(out)
