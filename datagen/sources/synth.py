"""A procedural world: textured boxes under a sun, ray cast in numpy, seen as panoramas.

The scene is a street (a road with markings, pavements, rows of facade boxes with window grids,
parked cars and kiosks; sky with a sun disc and clouds; hard shadows) or a hall (floor tiles,
walls with windows, pillars and furniture under ceiling lamps; hard shadows). It exists so that
cross-panorama pairs have exact labels: any pose can be rendered straight from the 3D scene
(`render_pinhole`) and compared with the crop the pipeline cuts from a panorama.

Coordinates are the world frame of `datagen.geometry` (x east, y down, z north); positions are
ENU metres mapped with `geometry.enu_to_world`. The ground (floor) is the plane y = 0.
Textures are analytic and box-filtered by each ray's footprint, so a panorama and a pinhole view
of similar resolution agree and distant detail does not alias.
"""
from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from datagen import DatagenError, __version__
from datagen import geometry as g
from datagen import locks, seeding, storage
from datagen.executor import check_workers, map_units

SCENE_KINDS = ("street", "room")
CAMERA_HEIGHT_M = 1.7
SCENE_SPACING_EAST_M = 200.0  # scenes of one dataset sit this far apart, so no pair spans two
DEFAULT_ORIGIN = (47.3769, 8.5417, 408.0)  # lat, lon, alt of ENU (0, 0, 0) with --geodetic
FOG_M = 100.0  # haze reaches the sky's colour at this distance ...
CULL_M = FOG_M  # ... so boxes wholly beyond it need not be traced (culling cannot show)
LAMP_M = 6.5  # reach of a ceiling lamp (room)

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
    road_half_m: float = 3.5
    path_length_m: float = 60.0


@dataclass
class SynthSummary:
    out: str
    catalog: str
    kind: str
    n_panos: int
    n_scenes: int
    width: int
    seed: int
    geodetic: bool
    seconds: float
    scenes: list = field(default_factory=list)   # dicts: scene_id, kind, seed, center_enu, length_m

    def __str__(self) -> str:
        return (f"{self.n_panos} {self.kind} panoramas ({self.width}x{self.width // 2}) in {self.n_scenes} "
                f"scene(s) -> {self.catalog} in {self.seconds:.1f} s")


# --- hashing and noise (deterministic, integer lattice) ---

_C1, _C2, _C3 = np.uint32(0x9E3779B1), np.uint32(0x85EBCA77), np.uint32(0xC2B2AE3D)


def _u32(a) -> np.ndarray:
    return np.asarray(a).astype(np.int64).astype(np.uint32)


def _mix(h: np.ndarray) -> np.ndarray:
    """uint32 avalanche -> float32 uniform in [0, 1)."""
    h = h ^ (h >> np.uint32(15))
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _hash(ix, iy, seed) -> np.ndarray:
    """Uniform [0, 1) per integer lattice point (ix, iy) and seed."""
    with np.errstate(over="ignore"):
        return _mix(_u32(ix) * _C1 + _u32(iy) * _C2 + _u32(seed) * _C3)


def _vnoise(x, y, seed) -> np.ndarray:
    fx0, fy0 = np.floor(x), np.floor(y)
    fx, fy = (x - fx0).astype(np.float32), (y - fy0).astype(np.float32)
    sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    with np.errstate(over="ignore"):
        hx = _u32(fx0) * _C1
        hy = _u32(fy0) * _C2 + _u32(seed) * _C3
        a, b = _mix(hx + hy), _mix(hx + _C1 + hy)
        c, d = _mix(hx + hy + _C2), _mix(hx + _C1 + hy + _C2)
    top = a + (b - a) * sx
    return top + (c + (d - c) * sx - top) * sy


def _fbm(x, y, f, seed, cell=1.0, octaves=4) -> np.ndarray:
    """Fractal value noise around 0 (about +-0.5); octaves finer than the footprint f fade out."""
    out = np.zeros(np.shape(x), np.float32)
    amp = 0.5
    f = np.maximum(f, 1e-6)
    for k in range(octaves):
        fade = np.clip(cell / f / 2.0 - 1.0, 0.0, 1.0).astype(np.float32)
        if not fade.any():
            break  # finer octaves are all below the footprint too
        out += np.float32(amp) * fade * (_vnoise(x / cell, y / cell, seed + 7919 * k) - np.float32(0.5))
        cell, amp = cell / 2.0, amp * 0.6
    return out.astype(np.float64)


def _patches(x, y, f, seed, cell, level) -> np.ndarray:
    """Blotches in [0, 1]: noise above `level`, with edges as sharp as the footprint allows."""
    n = _fbm(x, y, f, seed, cell=cell, octaves=4)
    soft = np.maximum(0.02, 0.5 * f / cell)
    return np.clip((n - level) / soft, 0.0, 1.0)


def _pulse(x, period, width, f) -> np.ndarray:
    """Box-filtered pulse train: fraction of [x - f/2, x + f/2] inside [k p, k p + width)."""
    f = np.maximum(f, 1e-5)

    def integral(t):
        k = np.floor(t / period)
        return k * width + np.clip(t - k * period, 0.0, width)
    return (integral(x + f / 2) - integral(x - f / 2)) / f


def _band(x, lo, hi, f) -> np.ndarray:
    """Box-filtered indicator of lo <= x < hi."""
    f = np.maximum(f, 1e-5)
    return np.clip((np.minimum(x + f / 2, hi) - np.maximum(x - f / 2, lo)) / f, 0.0, 1.0)


# --- the scene ---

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
                 np.array(col, float), np.array(par, float), sun, np.zeros((0, 3)), None, None, road, length)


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
                 rmin, rmax, half_w, length)


# --- ray casting ---

SKY, GROUND, SHELL = -1, -2, -3


def _near_boxes(scene: Scene, pos_w: np.ndarray, radius: float) -> np.ndarray:
    d = np.maximum(np.maximum(scene.box_min - pos_w, pos_w - scene.box_max), 0.0)
    return np.nonzero(np.linalg.norm(d, axis=1) < radius)[0]


def _slab(o, d, bmin, bmax):
    """Entry distance (inf when missed) and entry axis of rays against one box."""
    inv = 1.0 / d
    t1, t2 = (bmin - o) * inv, (bmax - o) * inv
    tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
    x, y, z = tmin[:, 0], tmin[:, 1], tmin[:, 2]
    tn = np.maximum(np.maximum(x, y), z)  # (column-wise: much faster than reductions over axis 1)
    tf = np.minimum(np.minimum(tmax[:, 0], tmax[:, 1]), tmax[:, 2])
    hit = (tn <= tf) & (tn > 1e-6)
    axis = np.where(x >= np.maximum(y, z), 0, np.where(y >= z, 1, 2))
    return np.where(hit, tn, np.inf), axis


BUNDLE = 256  # rays per bundle for culling; callers order rays so that bundles are compact tiles


def _bundles(o, d):
    """Bounding cone per run of BUNDLE consecutive rays: origin centre/radius, axis, tan of half-angle."""
    n = len(d)
    nb = -(-n // BUNDLE)
    pad = nb * BUNDLE - n
    dd = np.concatenate([d, np.repeat(d[-1:], pad, 0)]).reshape(nb, BUNDLE, 3)
    a = dd.sum(axis=1)
    a /= np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    cos_t = np.clip(np.einsum("tbj,tj->tb", dd, a).min(axis=1), -1.0, 1.0)
    tan_t = np.where(cos_t > 0.17, np.sqrt(np.maximum(1 - cos_t ** 2, 0)) / np.maximum(cos_t, 1e-9), np.inf)
    if o.ndim == 1:
        return np.broadcast_to(o, (nb, 3)), np.zeros(nb), a, tan_t
    oo = np.concatenate([o, np.repeat(o[-1:], pad, 0)]).reshape(nb, BUNDLE, 3)
    oc = oo.mean(axis=1)
    rho = np.linalg.norm(oo - oc[:, None], axis=2).max(axis=1)
    return oc, rho, a, tan_t


def _candidates(bundles, n, c, r):
    """Indices of rays in bundles that may pass within r of c (conservative cone test)."""
    oc, rho, a, tan_t = bundles
    w = c - oc
    along = np.einsum("tj,tj->t", w, a)
    dp = np.sqrt(np.maximum(np.einsum("tj,tj->t", w, w) - along ** 2, 0.0))
    rr = r + rho
    ok = np.nonzero((along >= -rr) & (dp <= rr + (along + rr) * tan_t))[0]
    if len(ok) == 0:
        return ok
    idx = (ok[:, None] * BUNDLE + np.arange(BUNDLE)).ravel()
    return idx[idx < n]


def _trace_boxes(scene, idx, o, d, t, obj, axis, any_hit=False):
    """Nearest box hits (updates t/obj/axis in place) or, with any_hit, a blocked mask."""
    bundles = _bundles(o, d) if len(d) else None
    blocked = np.zeros(len(d), bool) if any_hit else None
    for b in idx:
        if bundles is None:
            break
        lo, hi = scene.box_min[b], scene.box_max[b]
        sel = _candidates(bundles, len(d), (lo + hi) / 2, np.linalg.norm(hi - lo) / 2)
        if any_hit:
            sel = sel[~blocked[sel]]
        if len(sel) == 0:
            continue
        tb, ab = _slab(o[sel] if o.ndim == 2 else o, d[sel], lo, hi)
        if any_hit:
            blocked[sel] |= tb < t[sel]
            continue
        better = tb < t[sel]
        s = sel[better]
        t[s], obj[s], axis[s] = tb[better], b, ab[better]
    return blocked


def _trace(scene, o, d, box_idx):
    n = len(d)
    t = np.full(n, np.inf)
    obj = np.full(n, SKY, np.int64)
    axis = np.zeros(n, np.int64)
    if scene.room_min is None:
        down = d[:, 1] > 1e-9
        t[down] = -o[1] / d[down, 1]
        obj[down] = GROUND
        axis[down] = 1
    else:  # inside the shell: the exit face is the nearest wall/floor/ceiling
        tf = np.where(d > 0, (scene.room_max - o) / d, (scene.room_min - o) / d)
        axis[:] = tf.argmin(axis=1)
        t[:] = tf.min(axis=1)
        obj[:] = SHELL
    _trace_boxes(scene, box_idx, o, d, t, obj, axis)
    return t, obj, axis


# --- materials ---

def _face_uv(scene, p, obj, axis, normal):
    """Horizontal and vertical face coordinates (metres) of box hits, and face width/height."""
    b = np.maximum(obj, 0)
    lo, hi = scene.box_min[b], scene.box_max[b]
    along = np.where(axis == 0, 2, 0)  # an x face runs along z, a z face along x
    rows = np.arange(len(p))
    u = p[rows, along] - lo[rows, along]
    width = hi[rows, along] - lo[rows, along]
    v = -p[:, 1]
    height = -lo[:, 1]
    return u, v, width, height


def _facade(u, v, width, height, f, colour, prm, lit):
    style, floor_h, sp, ww, wh, hs = (prm[:, k] for k in range(6))
    hsi = hs.astype(np.int64) % 9973
    base = colour * (1.0 + 0.6 * _fbm(u, v, f, hsi, cell=2.0, octaves=6))[:, None]
    # weathering: blotchy stains with edges (blob features at several scales)
    stain = _patches(u, v, f, hsi + 1, cell=1.2, level=0.12)
    base = base * (1 - 0.3 * stain)[:, None]
    # bricks (style 0) or stone blocks (style 2): mortar lines and per-block tint, both filtered
    bh = np.where(style == 0, 0.12, 0.5)
    bw = np.where(style == 0, 0.36, 1.0)
    row = np.floor(v / bh)
    uu = u + (row % 2) * bw / 2
    block = _pulse(uu, bw, bw * 0.92, f) * _pulse(v, bh, bh * 0.85, f)
    tint = (_hash(np.floor(uu / bw), row, hs) - 0.5) * np.clip(bh / np.maximum(f, 1e-6) - 1.0, 0, 1)
    masonry = style != 1
    base = np.where(masonry[:, None], base * (0.78 + 0.22 * block)[:, None] * (1 + 0.25 * tint)[:, None], base)
    # plaster (style 1): a cornice band at every floor
    cornice = _pulse(v - floor_h * 0.97, floor_h, 0.18, f) * (v > 1.0)
    base = np.where((style == 1)[:, None], base * (1 + 0.25 * cornice)[:, None], base)
    # window grid, centred on the face; the ground floor has shop windows
    ncol = np.maximum(np.floor((width - 1.0) / sp), 1)
    margin = (width - ncol * sp) / 2
    ux = u - margin
    inside_u = _band(ux, 0.0, ncol * sp, f)
    nfl = np.maximum(np.floor((height - 1.0) / floor_h), 1)
    vy = v - floor_h * 0.3
    inside_v = _band(v, floor_h, nfl * floor_h, f)
    win_u = _pulse(ux - (sp - ww) / 2, sp, ww, f) * inside_u
    win_v = _pulse(vy, floor_h, wh, f) * inside_v
    frame_u = _pulse(ux - (sp - ww) / 2 + 0.1, sp, ww + 0.2, f) * inside_u
    frame_v = _pulse(vy + 0.1, floor_h, wh + 0.2, f) * inside_v
    shop = _band(v, 0.35, floor_h * 0.75, f) * _pulse(ux - 0.3, sp * 2, sp * 2 - 0.6, f) * inside_u
    pane = np.maximum(win_u * win_v, shop)
    frame = np.clip(np.maximum(frame_u * frame_v, shop) - pane, 0, 1)
    wid = _hash(np.floor(ux / sp) + 1000 * np.floor(vy / floor_h), hs, 17)
    glass = np.stack([0.30 + 0.25 * wid, 0.24 + 0.15 * wid, 0.18 + 0.1 * wid], axis=1)
    warm = (wid > 0.85)[:, None]
    glass = np.where(warm, np.array([0.45, 0.75, 0.90]), glass)
    # reflections: a vertical gradient inside each pane, plus a mullion cross
    gy = np.mod(vy, floor_h) / np.maximum(wh, 1e-3)
    glass = glass * (0.75 + 0.5 * np.clip(gy, 0, 1))[:, None]
    mull = np.maximum(_pulse(ux - sp / 2 + 0.03, sp, 0.06, f), _pulse(vy - wh * 0.62, floor_h, 0.06, f))
    glass = glass * (1 - 0.7 * mull)[:, None]
    # blinds drawn to a different height in every window, with slats
    wid2 = _hash(np.floor(ux / sp) + 1000 * np.floor(vy / floor_h), hs, 29)
    blind = _band(gy, 1.0 - wid2 * 0.9, 2.0, f / np.maximum(wh, 1e-3)) * (wid2 > 0.3)
    bcol = np.stack([0.55 + 0.35 * wid2, 0.6 + 0.3 * wid, 0.65 + 0.2 * wid2], axis=1)
    bcol = bcol * (0.8 + 0.2 * _pulse(vy, 0.08, 0.06, f))[:, None]
    glass = glass * (1 - blind)[:, None] + bcol * blind[:, None]
    # posters and signs at street level, one per 1.6 m cell where the hash says so
    cell_u = np.floor(u / 1.6)
    ph = _hash(cell_u, hs, 31)
    poster = _band(u - cell_u * 1.6, 0.2, 1.3, f) * _band(v, 0.7, 0.7 + 0.6 + 0.9 * ph, f) * (ph > 0.55)
    pcol = np.stack([_hash(cell_u, hs, 37), _hash(cell_u, hs, 41), _hash(cell_u, hs, 43)], axis=1)
    pstripe = _pulse(v * (1 + 3 * ph) + u * (ph - 0.5), 0.3, 0.15, f * (1 + 3 * ph))
    pcol = pcol * (0.5 + 0.5 * pstripe)[:, None] + 0.3 * _patches(u * 3, v * 3, f * 3, hsi + 2, 0.6, 0.0)[:, None]
    base = base * (1 - poster)[:, None] + pcol * poster[:, None]
    frame_col = np.where((style == 1)[:, None], np.array([0.85, 0.85, 0.85]), np.array([0.25, 0.25, 0.28]))
    alb = base * (1 - pane - frame)[:, None] + frame_col * frame[:, None]
    # glass is barely lambertian: shown as reflected light, darker in shadow
    emit = glass * pane[:, None] * (0.55 + 0.45 * lit)[:, None]
    return alb, emit


def _ground(scene, x, z, f):
    """Road with markings, kerbs and tiled pavements (street floor)."""
    xl = x - scene.center_enu[0]
    ax = np.abs(xl)
    rw = scene.road_half_m
    s = scene.seed
    asphalt = 0.32 + 0.45 * _fbm(x, z, f, s + 1, cell=0.8, octaves=6)
    asphalt = asphalt + 0.1 * _fbm(x, z, f, s + 2, cell=6.0, octaves=2)
    asphalt = asphalt * (1 - 0.35 * _patches(x, z, f, s + 4, cell=2.5, level=0.1))  # tar repairs
    asphalt = asphalt + 0.25 * _patches(x * 4, z * 4, f * 4, s + 6, cell=1.0, level=0.22)  # pale grit
    # manhole covers: one disc per 9 m cell
    mz = np.floor(z / 9.0)
    mx = (_hash(mz, s, 51) - 0.5) * 2 * (rw - 1.0)
    mr = np.hypot(xl - mx, z - mz * 9.0 - 4.5)
    disc = _band(mr, -1.0, 0.4, f)
    grid = 0.6 + 0.4 * _pulse(xl - mx + z, 0.12, 0.06, f)
    asphalt = asphalt * (1 - disc) + 0.22 * grid * disc * (1 - _band(mr, 0.33, 0.37, f) * 0.5)
    line = _band(xl, -0.08, 0.08, f) * _pulse(z + 1.5, 6.0, 3.0, f)
    edge = _band(ax, rw - 0.45, rw - 0.3, f)
    zebra = _band(np.mod(z - s % 17, 40.0), 0.0, 3.0, f) * _pulse(xl + 0.25, 1.0, 0.5, f) * _band(ax, 0, rw - 0.6, f)
    paint = np.clip(line + edge + zebra, 0, 1)
    road = np.stack([asphalt] * 3, axis=1) * (1 - paint)[:, None] + 0.85 * paint[:, None]
    kerb = _band(ax, rw, rw + 0.25, f)
    tile = _pulse(ax - rw - 0.25, 0.6, 0.56, f) * _pulse(z, 0.6, 0.56, f)
    tint = (_hash(np.floor((ax - rw - 0.25) / 0.6), np.floor(z / 0.6), s + 5) - 0.5) * np.clip(
        0.6 / np.maximum(f, 1e-6) - 1.0, 0, 1)
    pav = (0.55 + 0.35 * _fbm(x, z, f, s + 3, cell=1.5, octaves=6)) * (0.75 + 0.25 * tile) * (1 + 0.45 * tint)
    pav = pav * (1 - 0.3 * _patches(x, z, f, s + 7, cell=1.0, level=0.15))
    pav_col = np.stack([pav * 0.95, pav, pav * 1.05], axis=1)
    kerb_col = np.full((len(x), 3), 0.7)
    on_road = _band(ax, -1.0, rw, f)
    return (road * on_road[:, None] + kerb_col * (kerb * (1 - on_road))[:, None]
            + pav_col * (1 - on_road - kerb * (1 - on_road)).clip(0, 1)[:, None])


def _box_prop(u, v, f, colour, prm, mat):
    hs = prm[:, 5].astype(np.int64)
    noise = 1.0 + 0.4 * _fbm(u, v, f, hs % 7919, cell=0.7, octaves=4)
    alb = colour * noise[:, None]
    car = mat == CAR
    win = _band(v, prm[:, 1] * 0.6, prm[:, 1] * 0.92, f) * car
    alb = alb * (1 - win)[:, None] + np.array([0.2, 0.18, 0.16]) * win[:, None]
    stripes = _pulse(v, 0.5, 0.12, f) * (~car) * (prm[:, 0] == 1)
    alb = alb * (1 - 0.5 * stripes)[:, None]
    wheel = _band(v, 0.0, 0.35, f) * car
    return alb * (1 - 0.8 * wheel)[:, None]


def _room_surface(scene, p, axis, normal, f):
    """Floor tiles, wall panels with windows and a coffered ceiling (the hall's shell)."""
    s = scene.seed
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    floor = normal[:, 1] < -0.5
    ceil = normal[:, 1] > 0.5
    tile = _pulse(x, 0.8, 0.76, f) * _pulse(z, 0.8, 0.76, f)
    chk = (np.floor(x / 0.8) + np.floor(z / 0.8)) % 2
    chk_f = np.clip(0.8 / np.maximum(f, 1e-6) - 1.0, 0, 1)
    fl = (0.55 + 0.2 * (chk - 0.5) * chk_f + 0.3 * _fbm(x, z, f, s + 11, cell=0.6, octaves=5)) * (0.75 + 0.25 * tile)
    floor_col = np.stack([fl * 0.7, fl * 0.85, fl], axis=1)
    along = np.where(axis == 0, z, x)
    v = -y
    wall_n = 0.7 + 0.3 * _fbm(along, v, f, s + 12, cell=1.0, octaves=5)
    panel = _pulse(along, 1.2, 1.16, f)
    dado = _band(v, 0.0, 1.0, f)
    wall = np.stack([wall_n * 0.75, wall_n * 0.82, wall_n * 0.85], axis=1) * (0.85 + 0.15 * panel)[:, None]
    wall = wall * (1 - 0.35 * dado)[:, None]
    win = _pulse(along - 0.5, 3.0, 1.6, f) * _band(v, 1.0, 2.6, f) * (axis == 0)
    mull = _pulse(along - 1.27, 3.0, 0.06, f) * win
    ceil_col = (0.8 + 0.2 * _pulse(x, 1.5, 1.4, f) * _pulse(z, 1.5, 1.4, f))[:, None] * np.array([0.85, 0.85, 0.82])
    alb = np.where(floor[:, None], floor_col, np.where(ceil[:, None], ceil_col, wall))
    sky = np.stack([0.95 - 0.3 * np.clip(v - 1.0, 0, 1.6) / 1.6, 0.85 - 0.2 * np.clip(v - 1, 0, 1.6) / 1.6,
                    np.full_like(v, 0.7)], axis=1)
    emit = sky * (win * (1 - mull))[:, None]
    alb = alb * (1 - win)[:, None] + 0.15 * mull[:, None]
    return alb, emit


def _sky_gradient(d):
    t = np.sqrt(np.clip(-d[:, 1], 0, 1))
    horizon, zenith = np.array([0.92, 0.86, 0.80]), np.array([0.85, 0.55, 0.30])
    return horizon * (1 - t)[:, None] + zenith * t[:, None]


def _sky(scene, d):
    el = np.clip(-d[:, 1], -1, 1)
    col = _sky_gradient(d)
    # clouds on a plane 1 km up: fixed in the world like a real sky (no parallax over metres)
    k = 1.0 / np.maximum(el, 0.05)
    cu, cv = d[:, 0] * k, d[:, 2] * k
    cloud = np.clip((_fbm(cu * 2.0, cv * 2.0, 0.0, scene.seed + 99, cell=1.5, octaves=5) + 0.08) * 4, 0, 1)
    cloud = cloud * np.clip(el * 6, 0, 1)
    col = col * (1 - 0.8 * cloud)[:, None] + 0.97 * (0.8 * cloud)[:, None]
    cs = d @ scene.sun_dir
    col = col + np.array([0.6, 0.8, 0.9]) * (0.25 * np.exp((cs - 1) * 60))[:, None]
    sun = np.clip((cs - np.cos(np.deg2rad(1.6))) / (np.cos(np.deg2rad(1.2)) - np.cos(np.deg2rad(1.6))), 0, 1)
    return col * (1 - sun)[:, None] + sun[:, None]


def _shade(scene, o, d, pix_angle, box_idx):
    """Linear-ish BGR colour (N, 3) of rays from o (3,) along unit d (N, 3)."""
    t, obj, axis = _trace(scene, o, d, box_idx)
    col = np.zeros((len(d), 3))
    sky = obj == SKY
    if sky.any():
        col[sky] = _sky(scene, d[sky])
    hit = np.nonzero(~sky)[0]
    if len(hit) == 0:
        return col
    dh, th, ah, oh = d[hit], t[hit], axis[hit], obj[hit]
    p = o + dh * th[:, None]
    normal = np.zeros((len(hit), 3))
    normal[np.arange(len(hit)), ah] = -np.sign(dh[np.arange(len(hit)), ah])
    cos_i = np.abs(np.einsum("ij,ij->i", normal, dh))
    f = th * pix_angle / np.maximum(cos_i, 0.2)  # footprint of the ray on the surface, metres
    # light: the sun (street) or the nearest ceiling lamps (room), with hard shadows
    po = p + normal * 1e-4
    if scene.room_min is None:
        lam = np.clip(normal @ scene.sun_dir, 0, None)
        lit = np.zeros(len(hit))
        cand = np.nonzero(lam > 0)[0]
        if len(cand):
            sd = np.broadcast_to(scene.sun_dir, (len(cand), 3)).copy()
            tt = np.full(len(cand), np.inf)
            blocked = _trace_boxes(scene, _near_boxes(scene, o, CULL_M + 40), po[cand], sd, tt, None, None, True)
            lit[cand] = (~blocked).astype(float)
        direct = 0.75 * lam * lit
        ambient = 0.42 + 0.08 * np.clip(-normal[:, 1], 0, 1)
        shadow_term = lit
    else:
        direct = np.zeros(len(hit))
        ambient = np.full(len(hit), 0.35)
        near = _near_boxes(scene, o, CULL_M)
        shadow_term = np.zeros(len(hit))
        for lp in scene.lights:
            rel = lp - po
            dist = np.linalg.norm(rel, axis=1)
            sel = np.nonzero(dist < LAMP_M)[0]
            if len(sel) == 0:
                continue
            ld = rel[sel] / dist[sel, None]
            lam = np.clip(np.einsum("ij,ij->i", normal[sel], ld), 0, None)
            fall = lam * np.clip(1 - (dist[sel] / LAMP_M) ** 2, 0, 1) ** 2 * 1.6 / (1.0 + dist[sel] ** 2 * 0.12)
            on = np.nonzero(fall > 1e-4)[0]
            if len(on) == 0:
                continue
            s2 = sel[on]
            near_lamp = np.intersect1d(near, _near_boxes(scene, lp, LAMP_M))  # only these can occlude it
            blocked = _trace_boxes(scene, near_lamp, po[s2], ld[on], dist[s2].copy(), None, None, True)
            direct[s2] += fall[on] * (~blocked)
            shadow_term[s2] = np.maximum(shadow_term[s2], (~blocked) * np.clip(fall[on], 0, 1))
    emit = np.zeros((len(hit), 3))
    box = oh >= 0
    alb = np.zeros((len(hit), 3))
    if (oh == GROUND).any():
        gi = oh == GROUND
        alb[gi] = _ground(scene, p[gi, 0], p[gi, 2], f[gi])
    if (oh == SHELL).any():
        si = oh == SHELL
        alb[si], emit[si] = _room_surface(scene, p[si], ah[si], normal[si], f[si])
    if box.any():
        bi = np.nonzero(box)[0]
        b = oh[bi]
        u, v, width, height = _face_uv(scene, p[bi], b, ah[bi], normal[bi])
        top = normal[bi, 1] < -0.5
        mat = scene.box_material[b]
        fac = (mat == FACADE) & ~top
        if fac.any():
            k = bi[fac]
            alb[k], emit[k] = _facade(u[fac], v[fac], width[fac], height[fac], f[k], scene.box_colour[b[fac]],
                                      scene.box_params[b[fac]], shadow_term[k])
        other = ~fac
        if other.any():
            k = bi[other]
            uu = np.where(top[other], p[k, 0], u[other])
            vv = np.where(top[other], p[k, 2], v[other])
            alb[k] = _box_prop(uu, vv, f[k], scene.box_colour[b[other]], scene.box_params[b[other]], mat[other])
            roof = top[other] & (mat[other] == FACADE)
            alb[k[roof]] = (0.45 + 0.4 * _fbm(p[k[roof], 0], p[k[roof], 2], f[k[roof]], 5, 1.0, 4))[:, None] * 0.9
    c = alb * (ambient + direct)[:, None] + emit
    if scene.room_min is not None:  # lamps: bright discs on the ceiling
        for lp in scene.lights:
            q = p - lp
            disc = (np.hypot(q[:, 0], q[:, 2]) < 0.3) & (normal[:, 1] > 0.5)  # above the lamp
            c[disc] = 1.0
    fog = np.clip(th / FOG_M, 0, 1) ** 2
    c = c * (1 - fog)[:, None] + _sky_gradient(dh) * fog[:, None]
    col[hit] = c
    return col


def _to_bgr8(col: np.ndarray) -> np.ndarray:
    return np.clip(np.round(np.clip(col, 0, 1) ** (1 / 1.15) * 255), 0, 255).astype(np.uint8)


def _render_dirs(scene, position_enu, dirs_w, pix_angle, ss, out_hw):
    o = g.enu_to_world(np.asarray(position_enu, float))
    if scene.room_min is None and o[1] >= 0:
        raise DatagenError(f"camera at {tuple(position_enu)} is not above the ground")
    if scene.room_min is not None and not (np.all(o > scene.room_min) and np.all(o < scene.room_max)):
        raise DatagenError(f"camera at {tuple(position_enu)} is outside the room")
    hh, ww = dirs_w.shape[:2]
    # shade in 16x16 tiles so that each culling bundle is a compact cone
    tile = (np.arange(hh)[:, None] // 16) * (-(-ww // 16)) + np.arange(ww)[None, :] // 16
    order = np.argsort(tile.ravel(), kind="stable")
    flat = dirs_w.reshape(-1, 3)[order]
    flat = flat / np.linalg.norm(flat, axis=1, keepdims=True)
    flat = np.where(np.abs(flat) < 1e-12, 1e-12, flat)
    col = np.empty_like(flat)
    col[order] = _shade(scene, o, flat, pix_angle, _near_boxes(scene, o, CULL_M))
    h, w = out_hw
    col = col.reshape(h, ss, w, ss, 3).mean(axis=(1, 3))
    return _to_bgr8(col)


def render_equirect(scene: Scene, position_enu, heading_deg: float = 0.0, width: int = 1024,
                    height: int = 512, supersample: int = 1) -> np.ndarray:
    """Equirectangular panorama (BGR uint8) whose centre column faces compass bearing heading_deg."""
    ss = int(supersample)
    off = (np.arange(ss) + 0.5) / ss - 0.5
    u = (np.arange(width)[:, None] + off[None, :]).reshape(-1)
    v = (np.arange(height)[:, None] + off[None, :]).reshape(-1)
    lon, lat = np.broadcast_arrays(*g.pixel_to_lonlat(u[None, :], v[:, None], width, height))
    d_p = g.lonlat_to_direction(lon, lat)
    d_w = d_p @ g.panorama_to_world(heading_deg).T
    return _render_dirs(scene, position_enu, d_w, 2 * np.pi / (width * ss), ss, (height, width))


def render_pinhole(scene: Scene, position_enu, R_c2w, width: int, height: int, fov_deg: float,
                   supersample: int = 1) -> np.ndarray:
    """Pinhole view (BGR uint8) with camera-to-world rotation R_c2w (OpenCV axes)."""
    ss = int(supersample)
    rays = g.camera_rays(width * ss, height * ss, fov_deg)
    d_w = rays @ np.asarray(R_c2w, float).T
    return _render_dirs(scene, position_enu, d_w, 1.0 / g.focal_px(width * ss, fov_deg), ss, (height, width))


# --- the dataset: a path of panoramas and a catalog ---

def synth_path(kind: str, n: int, spacing_m: float, seed: int):
    """Scene-local ENU positions (n, 3) and compass headings (n,) along a meandering path north."""
    rng = seeding.generator(seed, 3)
    s = np.arange(n) * spacing_m + rng.uniform(-0.3, 0.3, n) * spacing_m
    s -= s.mean()
    lateral = 0.5 if kind == "street" else 0.8  # keeps clear of parked cars and pillars
    phase = rng.uniform(0, 2 * np.pi)
    x = lateral * np.sin(s / 9.0 + phase) + rng.uniform(-0.2, 0.2, n)
    up = CAMERA_HEIGHT_M + rng.uniform(-0.1, 0.2, n)
    if kind == "room":
        up = np.minimum(up, 1.8)
    bearing = np.rad2deg(np.arctan2(lateral / 9.0 * np.cos(s / 9.0 + phase), 1.0))
    heading = bearing + rng.uniform(-70.0, 70.0, n)
    # walkers turn around now and then; a heading near 0 would hide yaw/heading mix-ups
    heading = np.where(rng.random(n) < 0.25, heading + 180.0, heading)
    heading = np.where(np.abs(g.wrap_deg(heading)) < 3.0, heading + 11.0, heading)
    return np.stack([x, s, up], axis=1), np.round(np.mod(heading, 360.0), 3)


def scene_for(entry: dict) -> Scene:
    """The Scene a synth.json entry describes."""
    return make_scene(entry["kind"], entry["seed"], length_m=entry["length_m"], center_enu=entry["center_enu"])


def load_scenes(out) -> dict:
    """scene_id -> Scene for a synth output folder (from its synth.json)."""
    path = Path(out) / "synth.json"
    try:
        meta = json.loads(storage.read_bytes(path))
        return {e["scene_id"]: scene_for(e) for e in meta["scenes"]}
    except (KeyError, TypeError, ValueError) as e:
        raise DatagenError(f"{path}: not a synth description: {e}") from e


def _render_unit(unit) -> bytes:
    entry, pos, heading, width, ss = unit
    img = render_equirect(scene_for(entry), np.array(pos), heading, width, width // 2, ss)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not ok:
        raise DatagenError("JPEG encoding failed")
    return buf.tobytes()


@locks.locks_output("out", command="synth")
def synth_dataset(out, *, kind: str = "street", n_panos: int = 12, spacing_m: float = 3.0, width: int = 1024,
                  seed: int = 0, n_scenes: int = 2, geodetic: bool = False, origin=DEFAULT_ORIGIN,
                  supersample: int = 1, workers: int = 1, overwrite: bool = False) -> SynthSummary:
    """Render panoramas along paths through `n_scenes` procedural scenes; write DIR/catalog.csv."""
    seed, workers = seeding.check_seed(seed), check_workers(workers)
    import time
    t0 = time.perf_counter()
    if kind not in SCENE_KINDS:
        raise DatagenError(f"unknown scene {kind!r}: expected one of {', '.join(SCENE_KINDS)}")
    if n_panos < 1 or n_scenes < 1 or n_scenes > n_panos:
        raise DatagenError(f"need 1 <= n_scenes ({n_scenes}) <= n_panos ({n_panos})")
    if int(supersample) < 1:
        raise DatagenError(f"supersample must be >= 1 (got {supersample})")
    if not (spacing_m > 0) or width < 16 or width % 2:
        raise DatagenError(f"spacing must be > 0 and width an even number >= 16 (got {spacing_m}, {width})")
    out = Path(out)
    catalog = out / "catalog.csv"
    if catalog.exists() and not overwrite:
        raise DatagenError(f"{catalog}: already exists; pass --overwrite to replace it")
    per = [n_panos // n_scenes + (1 if k < n_panos % n_scenes else 0) for k in range(n_scenes)]
    rows, scenes, units = [], [], []
    for k, m in enumerate(per):
        scene_seed = int(seeding.sequence(seed, k).generate_state(1)[0])
        center = (k * SCENE_SPACING_EAST_M, 0.0, 0.0)
        length = max(m - 1, 1) * spacing_m * 1.3 + 4.0
        scene = make_scene(kind, scene_seed, length_m=length, center_enu=center)
        scene_id = f"synth_{kind}_{seed}_{k}"
        scenes.append({"scene_id": scene_id, "kind": kind, "seed": scene_seed, "center_enu": list(center),
                       "length_m": length})
        pos, head = synth_path(kind, m, spacing_m, scene_seed)
        pos = np.round(pos + np.array(center), 4)  # render from exactly what the catalog says
        for p in pos:
            if len(_near_boxes(scene, g.enu_to_world(p), 0.3)):
                raise DatagenError(f"internal: camera at {tuple(p)} is inside an object of scene {scene_id}")
        for i in range(m):
            pano_id = f"{scene_id}_{i:03d}"
            rows.append((pano_id, f"panoramas/{pano_id}.jpg", scene_id, pos[i], head[i]))
            units.append((scenes[-1], tuple(pos[i]), float(head[i]), int(width), int(supersample)))
    # a smaller earlier run must not leave panoramas the new catalog does not list
    keep = {Path(r[1]).name for r in rows}
    for name in storage.listdir(out / "panoramas"):
        if name.startswith("synth_") and name.endswith(".jpg") and name not in keep:
            storage.remove(out / "panoramas" / name)
    # one unit per panorama; the bytes do not depend on the worker count
    for r, jpg in zip(rows, map_units(_render_unit, units, workers)):
        storage.write_bytes(out / r[1], jpg)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    if geodetic:
        lat0, lon0, alt0 = (float(v) for v in origin)
        enu = np.array([r[3] for r in rows])
        lat, lon, alt = g.enu_to_geodetic(enu, lat0, lon0, alt0)
        w.writerow(["pano_id", "path", "scene_id", "lat", "lon", "alt_m", "heading_deg"])
        for r, a, b, c in zip(rows, lat, lon, alt):
            w.writerow([r[0], r[1], r[2], f"{a:.10f}", f"{b:.10f}", f"{c:.4f}", f"{r[4]:.3f}"])
    else:
        w.writerow(["pano_id", "path", "scene_id", "x_m", "y_m", "z_m", "heading_deg"])
        for r in rows:
            w.writerow([r[0], r[1], r[2], f"{r[3][0]:.4f}", f"{r[3][1]:.4f}", f"{r[3][2]:.4f}", f"{r[4]:.3f}"])
    meta = {"datagen_version": __version__, "kind": kind, "n_panos": n_panos, "spacing_m": spacing_m,
            "width": width, "seed": seed, "n_scenes": n_scenes, "supersample": supersample,
            "geodetic": bool(geodetic), "origin": list(origin) if geodetic else None, "scenes": scenes}
    storage.write_text(out / "synth.json", json.dumps(meta, indent=1, sort_keys=True) + "\n")
    storage.write_text(catalog, buf.getvalue())
    return SynthSummary(str(out), str(catalog), kind, n_panos, n_scenes, width, seed, bool(geodetic),
                        time.perf_counter() - t0, scenes)
