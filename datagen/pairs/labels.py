"""Label rows: what a pair's labels are, computed for windows of a unit's candidates.

A unit's views are an Arrow table (the id and place columns stay Arrow) plus its numeric columns
as numpy arrays (NUMERIC_VIEW_COLUMNS); a pair is two rows (view1[k], view2[k]) of it. Every
angle, rotation, bin and overlap class comes from `datagen.geometry`, and a candidate's overlap
class (which the mix cuts by) is taken from the very rotation its labels carry, so the two can
never disagree. Types and column names are pairs.parquet's (datagen.shards.pairs).

A unit labels its candidates a window at a time (LABEL_ROWS, `Labeller`), so label rows (~390
bytes a pair, ~230 more with the views' cameras) never all exist at once: what it holds for every candidate is the compact form
(candidates.Candidates, ~23 bytes). What is per view (rotations, positions, the id columns) is
made once per unit.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from datagen import DatagenError
from datagen import geometry as geo
from datagen.pairs.candidates import Candidates, ViewIds
from datagen.pairs.fractions import fraction_arrays, fraction_classes, pair_fractions
from datagen.shards.layout import SPLITS
from datagen.shards.layout import VIEW_CAMERA_COLUMNS
from datagen.shards.pairs import (CAMERA_COLUMNS, CAMERA_VIEW_COLUMN, CRC_COLUMNS, FRACTION_COLUMNS, INDEX_COLUMNS,
                                  LABEL_SCHEMA, list_column, overlap_names)

CHUNK = 1 << 18  # pairs per block: keeps the (m, 3, 3) temporaries in cache
LABEL_ROWS = 16384  # candidates labelled at once
# the numeric view columns labels and selection read (the string ones stay Arrow)
NUMERIC_VIEW_COLUMNS = ("yaw_deg", "pitch_deg", "roll_deg", "world_yaw_deg", "east_m", "north_m", "up_m")
# What the cuts need of a candidate: its order key, split, kind and class (its overlap class, or its
# angle bin under an angle-balanced mix; never written out).
COMPACT = ("_key", "_split", "_kind", "_cls")
# Labeller.batch's columns, in order: the labels (no pair_id yet), the views' crc32 and where their
# JPEGs lie (pairs.parquet columns), the compact ones.
CANDIDATE_COLUMNS = (*LABEL_SCHEMA.names[1:], *CRC_COLUMNS, *INDEX_COLUMNS, *COMPACT)


# --- per view ---

def numeric_columns(table: pa.Table) -> dict[str, np.ndarray]:
    """The views' NUMERIC_VIEW_COLUMNS as numpy arrays."""
    return {n: table.column(n).to_numpy() for n in NUMERIC_VIEW_COLUMNS}


def view_rotations(views: Mapping[str, np.ndarray]) -> np.ndarray:
    """World-to-camera rotation of every view (n, 3, 3), from its world yaw, pitch and roll."""
    roll = np.asarray(views["roll_deg"], np.float64) if "roll_deg" in views else 0.0
    return geo.world_to_camera(np.asarray(views["world_yaw_deg"], np.float64),
                               np.asarray(views["pitch_deg"], np.float64), roll)


def matrices(m: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """m[rows] for a stack of matrices, by np.take (~3x faster), in the very layout m[rows] has:
    matmul's results depend on its operands' layout (it hands BLAS transposed ones as such)."""
    if m.flags.c_contiguous:
        return np.take(m, rows, axis=0)
    t = np.swapaxes(m, -1, -2)
    return np.swapaxes(np.take(t, rows, axis=0), -1, -2) if t.flags.c_contiguous else m[rows]


def view_positions(views: Mapping[str, np.ndarray]) -> np.ndarray:
    """(n, 3) east, north, up of every view; zeros where the table has no positions."""
    if all(c in views for c in ("east_m", "north_m", "up_m")):
        return np.stack([np.asarray(views[c], np.float64) for c in ("east_m", "north_m", "up_m")], axis=1)
    return np.zeros((len(views["world_yaw_deg"]), 3))


# --- per pair ---

def angle_classes(angle_deg: np.ndarray) -> np.ndarray:
    """The overlap class of each angle as its code (index into geometry.OVERLAP_CLASSES, int64): the
    thresholds of geometry.overlap_class, without its strings (NaN is 'none' there too)."""
    a = np.asarray(angle_deg, np.float64).reshape(-1)
    large, small, none = (geo.OVERLAP_CLASSES.index(c) for c in ("large", "small", "none"))
    return np.where(a < geo.LARGE_MAX_DEG, large, np.where(a <= geo.SMALL_MAX_DEG, small, none)).astype(np.int64)


def angle_bins(angle_deg: np.ndarray, bins: int) -> np.ndarray:
    """Bin of each geodesic angle among `bins` equal bins of [0, 180] (180 itself in the last), int16."""
    a = np.asarray(angle_deg, np.float64).reshape(-1)
    return np.clip(np.floor(a * (bins / 180.0)), 0, bins - 1).astype(np.int16)


def numeric_labels(views: Mapping[str, np.ndarray], view1: np.ndarray, view2: np.ndarray, rotations: np.ndarray,
                   pano_code: np.ndarray, enu: np.ndarray) -> dict[str, np.ndarray]:
    """The numeric label columns (no ids, no overlap class name) for pairs of rows (view1[k], view2[k]).

    rotations (view_rotations), pano_code (equal for the views of one pano_id) and enu (n, 3,
    view_positions) are made once for many calls on the same views.
    """
    def col(name, rows):
        return np.asarray(views[name], dtype=np.float64).take(rows)

    Rv = rotations  # per view, then indexed per pair
    wy1, wy2 = col("world_yaw_deg", view1), col("world_yaw_deg", view2)
    p1, p2 = col("pitch_deg", view1), col("pitch_deg", view2)
    rel_yaw = geo.wrap_deg(wy2 - wy1)
    same = pano_code.take(view1) == pano_code.take(view2)
    m = len(view1)
    rot = np.empty((m, 3, 3))
    t = np.empty((m, 3))
    dist = np.empty(m)
    for s0 in range(0, m, CHUNK):
        i1, i2 = view1[s0:s0 + CHUNK], view2[s0:s0 + CHUNK]
        R1 = matrices(Rv, i1)
        rot[s0:s0 + CHUNK] = geo.relative_rotation(R1, matrices(Rv, i2))
        d = np.take(enu, i2, axis=0) - np.take(enu, i1, axis=0)
        d[same[s0:s0 + CHUNK]] = 0.0  # within one panorama: no translation (and NaN positions are fine)
        t[s0:s0 + CHUNK] = np.matmul(R1, geo.enu_to_world(d)[..., None])[..., 0]
        dist[s0:s0 + CHUNK] = np.linalg.norm(d, axis=1)
    angle = geo.geodesic_deg(rot)
    return {
        "yaw1_deg": col("yaw_deg", view1), "yaw2_deg": col("yaw_deg", view2),
        "world_yaw1_deg": wy1, "world_yaw2_deg": wy2,
        "pitch1_deg": p1, "pitch2_deg": p2,
        "rel_yaw_deg": rel_yaw, "rel_yaw_bin": geo.angle_to_bin(rel_yaw),
        "pitch1_bin": geo.angle_to_bin(p1), "pitch2_bin": geo.angle_to_bin(p2),
        "rotation": rot.reshape(-1, 9), "angle_deg": angle,
        "translation": t, "translation_m": dist,
    }


def class_counts(rows) -> np.ndarray:
    """Label rows per (split, kind, overlap class) (2, 2, 3), from their _split, _kind and overlap
    columns: the overlap class, whatever class the cuts used (an angle-balanced mix cuts by angle bin)."""
    split, kind = (rows.column(k).to_numpy().astype(np.int64) for k in ("_split", "_kind"))
    ov = pc.index_in(rows.column("overlap"), value_set=pa.array(geo.OVERLAP_CLASSES)).to_numpy(zero_copy_only=False)
    return np.bincount((split * 2 + kind) * 3 + ov.astype(np.int64), minlength=12).reshape(2, 2, 3)


class Labeller:
    """Label rows for windows of one unit's candidates, from its views (Arrow table + numpy columns)."""

    def __init__(self, table: pa.Table, views: dict, ids: ViewIds, thresholds: tuple | None = None,
                 angle_bins: int = 0):
        """thresholds: (large, none) for --overlap-by fraction (every candidate's fractions computed
        and its class taken from them); None for the angle rule (the fractions left null here, for
        the shuffle to fill in for the kept pairs: datagen.pairs.fractions.fill_fractions)."""
        self.views, self.ids, self.thresholds, self.angle_bins = views, ids, thresholds, angle_bins
        self.rot = view_rotations(views)
        self.enu = view_positions(views)
        self.col = {n: table.column(n).combine_chunks() for n in ("view_id", "pano_id", "shard")}
        # each view's camera; null where the views table has none (rendered before the cameras)
        self.camera = {n: table.column(n).combine_chunks() if n in table.column_names else None
                       for n in VIEW_CAMERA_COLUMNS}
        self.off, self.size = (table.column(n).to_numpy().astype(np.int64) for n in ("offset", "size"))
        crc = table.column("crc32")
        if crc.null_count:
            raise DatagenError(f"views.parquet: {crc.null_count} view(s) have no crc32; rerun datagen render")
        self.crc = crc.to_numpy().astype(np.int64)

    def batch(self, c: Candidates, lo: int, hi: int) -> pa.RecordBatch:
        """Rows lo..hi of the candidates (CANDIDATE_COLUMNS); their overlap class also goes into c.cls."""
        v1, v2 = c.view1[lo:hi], c.view2[lo:hi]
        num = numeric_labels(self.views, v1, v2, self.rot, self.ids.pano_code, self.enu)
        split, kind = c.split[lo:hi], c.kind[lo:hi]
        r1, r2 = pa.array(v1), pa.array(v2)
        cameras = {}
        for name in CAMERA_COLUMNS:  # the view's own camera, as views.parquet holds it
            field = LABEL_SCHEMA.field(name)
            rows = r1 if "1" in name else r2
            src = self.camera[CAMERA_VIEW_COLUMN[name]]
            cameras[name] = pa.nulls(len(rows), field.type) if src is None else src.take(rows).cast(field.type)
        if self.thresholds is None:
            cls = angle_classes(num["angle_deg"]).astype(np.int8)
            fractions = [pa.nulls(hi - lo, pa.float64())] * 2
        else:
            o12, o21, ok = pair_fractions({"rotation": num["rotation"], **cameras})
            if not ok.all():
                j = int(np.flatnonzero(~ok)[0])
                raise DatagenError(
                    f"--overlap-by fraction: view {self.col['view_id'][int(v1[j])].as_py()} or "
                    f"{self.col['view_id'][int(v2[j])].as_py()} has no camera in views.parquet (rendered before "
                    "the cameras); rerun datagen render or use --overlap-by angle")
            cls = fraction_classes(o12, o21, self.thresholds)
            fractions = fraction_arrays(o12, o21)
        cut = cls if not self.angle_bins else angle_bins(num["angle_deg"], self.angle_bins)
        c.cls[lo:hi] = cut
        scene = self.ids.scene
        strings = {"view1": (self.col["view_id"], r1), "view2": (self.col["view_id"], r2),
                   "pano1": (self.col["pano_id"], r1), "pano2": (self.col["pano_id"], r2),
                   "scene1": (self.ids.scenes, pa.array(scene.take(v1))),
                   "scene2": (self.ids.scenes, pa.array(scene.take(v2)))}
        out = {}
        for field in LABEL_SCHEMA:
            name = field.name
            if name == "pair_id":
                continue
            if name in CAMERA_COLUMNS:
                out[name] = cameras[name]
            elif name in FRACTION_COLUMNS:
                out[name] = fractions[FRACTION_COLUMNS.index(name)]
            elif name in strings:
                src, rows = strings[name]
                out[name] = src.take(rows)
            elif name == "split":
                out[name] = pa.array(SPLITS, pa.string()).take(pa.array(split.astype(np.int64)))
            elif name == "overlap":
                out[name] = overlap_names(cls)
            elif name in ("rotation", "translation"):
                out[name] = list_column(num[name])
            else:
                dtype = np.int64 if pa.types.is_integer(field.type) else np.float64
                out[name] = pa.array(num[name].astype(dtype, copy=False))
        for name, rows in zip(CRC_COLUMNS, (v1, v2)):
            out[name] = pa.array(self.crc.take(rows))
        for j, rows in (("1", v1), ("2", v2)):
            out[f"view{j}_shard"] = self.col["shard"].take(pa.array(rows))
            out[f"view{j}_offset"] = pa.array(self.off.take(rows))
            out[f"view{j}_size"] = pa.array(self.size.take(rows))
        out["_key"] = pa.array(c.key[lo:hi], pa.uint64())
        out["_split"], out["_kind"] = (pa.array(x.astype(np.int8)) for x in (split, kind))
        out["_cls"] = pa.array(np.asarray(cut).astype(np.int16))
        return pa.RecordBatch.from_pydict(out)
