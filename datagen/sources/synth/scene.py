"""The procedural scenes: a street or a hall of textured boxes, built deterministically from a seed.

Coordinates are the world frame of `datagen.geometry` (x east, y down, z north); the ground
(floor) is the plane y = 0. A scene runs along north around a walkable path.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagen import DatagenError
from datagen.runtime import seeding

SCENE_KINDS = ("street", "room")

# materials of boxes
FACADE, CAR, KIOSK, PILLAR, TABLE = 0, 1, 2, 3, 4


@dataclass(frozen=True, eq=False)
class Scene:
    kind: str
    seed: int
    center_enu: tuple            # where the scene's local origin sits in ENU metres
    box_min: np.ndarray          # (N, 3) world frame
    box_max: np.ndarray          # (N, 3)
    box_material: np.ndarray     # (N,) int
    box_colour: np.ndarray       # (N, 3) BGR albedo in [0, 1]
    box_params: np.ndarray       # (N, 6) per material: style, floor height, window spacing, w, h, hash seed
    sun_dir: np.ndarray          # (3,) unit, towards the sun (street)
    lights: np.ndarray           # (L, 3) point lamps (room), world frame
    room_min: np.ndarray | None  # interior shell (room), world frame
    room_max: np.ndarray | None
    road_half_m: float = 3.5     # half the road (street) or the hall (room) width


def make_scene(kind: str = "street", seed: int = 0, *, length_m: float = 60.0,
               center_enu=(0.0, 0.0, 0.0)) -> Scene:
    """A deterministic scene around a walkable path of `length_m` metres along north."""
    if kind not in SCENE_KINDS:
        raise DatagenError(f"unknown scene {kind!r}: expected one of {', '.join(SCENE_KINDS)}")
    if kind == "street":
        return _make_street(int(seed), float(length_m), tuple(float(c) for c in center_enu))
    return _make_room(int(seed), float(length_m), tuple(float(c) for c in center_enu))


def _make_street(seed, length, center) -> Scene:
    rng = seeding.generator(seed, 1)
    cx, cz = center[0], center[1]  # world x = east, world z = north
    road = float(rng.uniform(3.2, 4.2))
    pave = float(rng.uniform(2.5, 3.5))
    half = length / 2 + 60.0
    bmin, bmax, mat, col, par = [], [], [], [], []
    palette = np.array([[0.45, 0.55, 0.75], [0.35, 0.42, 0.62], [0.70, 0.75, 0.80], [0.40, 0.60, 0.70],
                        [0.30, 0.35, 0.50], [0.60, 0.65, 0.55], [0.50, 0.50, 0.52], [0.55, 0.70, 0.85],
                        [0.65, 0.55, 0.45], [0.30, 0.45, 0.70]])  # BGR: bricks, plaster, stone, greys
    for side in (-1.0, 1.0):
        front = road + pave
        z = -half
        while z < half:
            w = float(rng.uniform(7.0, 16.0))
            gap = float(rng.uniform(0.0, 4.0)) if rng.random() < 0.35 else 0.0
            h = float(rng.uniform(7.0, 22.0))
            depth = float(rng.uniform(8.0, 14.0))
            setback = float(rng.uniform(0.0, 1.2)) if rng.random() < 0.4 else 0.0
            x0 = front + setback
            xa, xb = (cx + x0, cx + x0 + depth) if side > 0 else (cx - x0 - depth, cx - x0)
            bmin.append((xa, -h, cz + z))
            bmax.append((xb, 0.0, cz + z + w))
            mat.append(FACADE)
            col.append(palette[rng.integers(len(palette))] * rng.uniform(0.85, 1.1, 3))
            floor_h = float(rng.uniform(2.8, 3.6))
            sp = float(rng.uniform(1.8, 3.2))
            par.append((rng.integers(3), floor_h, sp, sp * rng.uniform(0.35, 0.6),
                        floor_h * rng.uniform(0.4, 0.6), rng.integers(1 << 30)))
            z += w + gap
    # close the street at both ends so that views along it end in facades
    for end in (-1.0, 1.0):
        z0 = cz + end * (half + 1.0)
        h = float(rng.uniform(10.0, 20.0))
        bmin.append((cx - road - pave - 14.0, -h, min(z0, z0 + end * 10)))
        bmax.append((cx + road + pave + 14.0, 0.0, max(z0, z0 + end * 10)))
        mat.append(FACADE)
        col.append(palette[rng.integers(len(palette))])
        par.append((rng.integers(3), 3.2, 2.5, 1.2, 1.6, rng.integers(1 << 30)))
    # parked cars along the kerbs and kiosks/planters on the pavements
    cars = [[0.15, 0.15, 0.70], [0.70, 0.35, 0.10], [0.85, 0.85, 0.85], [0.15, 0.15, 0.15], [0.20, 0.55, 0.30],
            [0.10, 0.60, 0.85]]
    for side in (-1.0, 1.0):
        z = -half + float(rng.uniform(0, 8))
        while z < half - 5:
            if rng.random() < 0.55:
                ln, wd, ht = float(rng.uniform(3.8, 4.8)), float(rng.uniform(1.6, 1.9)), float(rng.uniform(1.3, 1.7))
                x0 = road - 0.2 - wd
                xa, xb = (cx + x0, cx + x0 + wd) if side > 0 else (cx - x0 - wd, cx - x0)
                bmin.append((xa, -ht, cz + z))
                bmax.append((xb, 0.0, cz + z + ln))
                mat.append(CAR)
                col.append(np.array(cars[rng.integers(len(cars))]) * rng.uniform(0.8, 1.1))
                par.append((0, ht, 0, 0, 0, rng.integers(1 << 30)))
            z += float(rng.uniform(5.5, 11.0))
        z = -half + float(rng.uniform(0, 10))
        while z < half - 3:
            wd, ln, ht = float(rng.uniform(0.8, 2.2)), float(rng.uniform(0.8, 2.5)), float(rng.uniform(0.6, 2.6))
            x0 = road + float(rng.uniform(0.5, pave - wd - 0.3)) if pave - wd - 0.3 > 0.5 else road + 0.5
            xa, xb = (cx + x0, cx + x0 + wd) if side > 0 else (cx - x0 - wd, cx - x0)
            bmin.append((xa, -ht, cz + z))
            bmax.append((xb, 0.0, cz + z + ln))
            mat.append(KIOSK)
            col.append(rng.uniform(0.2, 0.85, 3))
            par.append((rng.integers(2), ht, 0, 0, 0, rng.integers(1 << 30)))
            z += float(rng.uniform(7.0, 16.0))
    el, az = np.deg2rad(rng.uniform(30.0, 50.0)), np.deg2rad(rng.uniform(0.0, 360.0))
    sun = np.array([np.cos(el) * np.sin(az), -np.sin(el), np.cos(el) * np.cos(az)])
    return Scene("street", seed, center, np.array(bmin, float), np.array(bmax, float), np.array(mat, int),
                 np.array(col, float), np.array(par, float), sun, np.zeros((0, 3)), None, None, road)


def _make_room(seed, length, center) -> Scene:
    rng = seeding.generator(seed, 2)
    cx, cz = center[0], center[1]
    half_w = float(rng.uniform(4.5, 6.0))
    height = float(rng.uniform(3.2, 4.2))
    half_l = length / 2 + 8.0
    rmin = np.array([cx - half_w, -height, cz - half_l])
    rmax = np.array([cx + half_w, 0.0, cz + half_l])
    bmin, bmax, mat, col, par = [], [], [], [], []
    # pillars in two rows, tables and cabinets along the walls
    step = float(rng.uniform(5.0, 7.0))
    xoff = half_w * float(rng.uniform(0.45, 0.6))
    z = -half_l + step / 2
    pcol = rng.uniform(0.55, 0.8, 3)
    while z < half_l:
        for side in (-1.0, 1.0):
            s = 0.25 + 0.1 * rng.random()
            bmin.append((cx + side * xoff - s, -height, cz + z - s))
            bmax.append((cx + side * xoff + s, 0.0, cz + z + s))
            mat.append(PILLAR)
            col.append(pcol)
            par.append((0, height, 0, 0, 0, rng.integers(1 << 30)))
        z += step
    z = -half_l + 1.0
    while z < half_l - 2:
        side = 1.0 if rng.random() < 0.5 else -1.0
        wd, ln, ht = float(rng.uniform(0.5, 1.0)), float(rng.uniform(1.0, 2.5)), float(rng.uniform(0.7, 2.0))
        xa = cx + side * half_w - (wd if side > 0 else 0.0) - side * 0.05
        bmin.append((xa, -ht, cz + z))
        bmax.append((xa + wd, 0.0, cz + z + ln))
        mat.append(TABLE)
        col.append(rng.uniform(0.15, 0.7, 3))
        par.append((rng.integers(2), ht, 0, 0, 0, rng.integers(1 << 30)))
        z += ln + float(rng.uniform(1.5, 4.0))
    lamps = []
    z = -half_l + 2.0
    while z < half_l:
        lamps.append((cx + float(rng.uniform(-1, 1)), -height + 0.6, cz + z))
        z += 4.5
    return Scene("room", seed, center, np.array(bmin, float), np.array(bmax, float), np.array(mat, int),
                 np.array(col, float), np.array(par, float), np.array([0.0, -1.0, 0.0]), np.array(lamps, float),
                 rmin, rmax, half_w)
