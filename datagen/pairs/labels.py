"""The labels of chosen pairs: pure functions on column arrays, conventions from datagen.geometry.

A views table is a mapping of column name -> numpy array (one row per view), with the
views.parquet columns; a pair is two row indices (view1[k], view2[k]) into it. Every angle,
rotation, bin and overlap class comes from `datagen.geometry`, so selection (which needs the
overlap class of candidates) and the written labels can never disagree.
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from datagen import geometry as geo

# The label columns of pairs.parquet and of every sample's JSON (then `shard` and `index`).
LABEL_COLUMNS = (
    "pair_id", "view1", "view2", "pano1", "pano2", "scene1", "scene2", "split",
    "yaw1_deg", "yaw2_deg", "world_yaw1_deg", "world_yaw2_deg", "pitch1_deg", "pitch2_deg",
    "rel_yaw_deg", "rel_yaw_bin", "pitch1_bin", "pitch2_bin", "rotation", "angle_deg", "overlap",
    "translation", "translation_m",
)
CHUNK = 1 << 18  # pairs per block: keeps the (m, 3, 3) temporaries in cache


# --- the views table ---

def encode(strings) -> tuple[np.ndarray, np.ndarray]:
    """(sorted unique values, code of each element): np.unique(return_inverse) via one argsort."""
    x = np.asarray(strings)
    order = np.argsort(x, kind="stable")
    xs = x[order]
    new = np.r_[True, xs[1:] != xs[:-1]] if len(xs) else np.zeros(0, bool)
    codes = np.empty(len(x), np.int64)
    codes[order] = np.cumsum(new) - 1
    return xs[new], codes


def scene_ids(views: Mapping[str, np.ndarray]) -> np.ndarray:
    """scene_id, or the pano_id where the catalog gave none."""
    pano = np.asarray(views["pano_id"]).astype(str)
    if "scene_id" not in views:
        return pano
    raw = np.asarray(views["scene_id"])
    if raw.dtype.kind == "U":
        missing = raw == ""
    else:
        missing = np.array([s is None or (isinstance(s, float) and math.isnan(s)) or str(s) == "" for s in raw],
                           dtype=bool)
    out = raw.astype(str)
    out[missing] = pano[missing]
    return out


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
    return np.zeros((len(views["pano_id"]), 3))


# --- labels ---

def pair_angles(rotations: np.ndarray, view1: np.ndarray, view2: np.ndarray) -> np.ndarray:
    """Geodesic angle (degrees) of each pair's relative rotation, exactly as pair_labels computes it."""
    out = np.empty(len(view1))
    for s0 in range(0, len(view1), CHUNK):
        i1, i2 = view1[s0:s0 + CHUNK], view2[s0:s0 + CHUNK]
        out[s0:s0 + CHUNK] = geo.geodesic_deg(geo.relative_rotation(rotations[i1], rotations[i2]))
    return out


def overlap_codes(angle_deg: np.ndarray) -> np.ndarray:
    """Index into geometry.OVERLAP_CLASSES of each angle's overlap class (int64): the thresholds of
    geometry.overlap_class, without its strings (NaN is 'none' there too)."""
    a = np.asarray(angle_deg, np.float64).reshape(-1)
    large, small, none = (geo.OVERLAP_CLASSES.index(c) for c in ("large", "small", "none"))
    return np.where(a < geo.LARGE_MAX_DEG, large, np.where(a <= geo.SMALL_MAX_DEG, small, none)).astype(np.int64)


STRING_COLUMNS = ("view1", "view2", "pano1", "pano2", "scene1", "scene2", "overlap")


def numeric_labels(views: Mapping[str, np.ndarray], view1: np.ndarray, view2: np.ndarray,
                   rotations: np.ndarray | None = None, pano_code: np.ndarray | None = None,
                   enu: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The numeric label columns (no ids, no overlap class name) for pairs of rows (view1[k], view2[k]).

    rotations (view_rotations), pano_code (equal for the views of one pano_id) and enu (n, 3)
    may be given once for many calls on the same views.
    """
    def col(name, rows):
        return np.asarray(views[name], dtype=np.float64).take(rows)

    Rv = view_rotations(views) if rotations is None else rotations  # per view, then indexed per pair
    wy1, wy2 = col("world_yaw_deg", view1), col("world_yaw_deg", view2)
    p1, p2 = col("pitch_deg", view1), col("pitch_deg", view2)
    rel_yaw = geo.wrap_deg(wy2 - wy1)
    if pano_code is None:
        _, pano_code = encode(np.asarray(views["pano_id"]).astype(str))
    same = pano_code.take(view1) == pano_code.take(view2)
    if enu is None:
        enu = view_positions(views)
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


def pair_labels(views: Mapping[str, np.ndarray], view1: np.ndarray, view2: np.ndarray,
                rotations: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Label columns (without pair_id/split/shard/index) for pairs of rows (view1[k], view2[k])."""
    out = numeric_labels(views, view1, view2, rotations)
    pano_id = np.asarray(views["pano_id"]).astype(str)
    scenes = scene_ids(views)
    view_id = np.asarray(views["view_id"]).astype(str)
    out.update({"view1": view_id[view1], "view2": view_id[view2], "pano1": pano_id[view1],
                "pano2": pano_id[view2], "scene1": scenes[view1], "scene2": scenes[view2],
                "overlap": np.asarray(geo.overlap_class(out["angle_deg"])).reshape(-1).astype(str)})
    return out
