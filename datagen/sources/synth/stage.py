"""The synth stage: panoramas along paths through procedural scenes, and the catalog that lists them.

DIR/panoramas/*.jpg, DIR/catalog.csv (pano_id, path, scene_id, x_m/y_m/z_m or lat/lon/alt_m,
heading_deg) and DIR/synth.json (the scenes, so that any pose can be rendered again).
"""
from __future__ import annotations

import csv
import io
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from datagen import DatagenError, __version__
from datagen import geometry as g
from datagen import storage
from datagen.runtime import locks, seeding
from datagen.runtime.executor import check_workers, map_units
from datagen.sources.synth.camera import render_equirect
from datagen.sources.synth.raycast import near_boxes
from datagen.sources.synth.scene import SCENE_KINDS, Scene, make_scene

CAMERA_HEIGHT_M = 1.7
SCENE_SPACING_EAST_M = 200.0  # scenes of one dataset sit this far apart, so no pair spans two
DEFAULT_ORIGIN = (47.3769, 8.5417, 408.0)  # lat, lon, alt of ENU (0, 0, 0) with --geodetic

# Bounds of synth_dataset's options. A panorama has (width x supersample)^2 / 2 rays, and a ray costs
# about 500-650 bytes of memory and 3-5 us: 4096 x 2048 rays take about 5 GB (a hall: 5.2 GB) and
# 30-45 s per worker.
MAX_WIDTH = 4096             # the pipeline's 256 px, 90-degree crops need 1024
MAX_SUPERSAMPLE = 8
MAX_RAYS_PER_ROW = 4096      # width x supersample
MAX_PANOS = 10_000
SPACING_RANGE_M = (0.1, 100.0)
MAX_PATH_M = 10_000.0        # path length of one scene (a longer scene is slow to build)
ALT_RANGE_M = (-11_000.0, 100_000.0)
# With --geodetic the flat world sits on the tangent plane at the origin while a catalog reads it
# in its own frame at the panoramas' centroid: scene k is 200 k m east, so 10 scenes tilt the two
# frames by 1.4e-4 rad (1.6 mm on a 10 m translation); more would bend the translation labels.
MAX_GEODETIC_SCENES = 10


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
    """One panorama as JPEG bytes: (synth.json scene entry, ENU position, heading, width, supersample)."""
    entry, pos, heading, width, ss = unit
    img = render_equirect(scene_for(entry), np.array(pos), heading, width, width // 2, ss)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not ok:
        raise DatagenError("JPEG encoding failed")
    return buf.tobytes()


def _number(name: str, value, lo, hi, *, integer: bool = False, unit: str = ""):
    """value as int or float if it lies in [lo, hi], else a one-line DatagenError naming the option."""
    ok_types = (int, np.integer) if integer else (int, float, np.integer, np.floating)
    if isinstance(value, bool) or not isinstance(value, ok_types):
        raise DatagenError(f"{name} must be {'an integer' if integer else 'a number'}, got {value!r}")
    v = int(value) if integer else float(value)
    if not lo <= v <= hi:  # (NaN fails too)
        show = str if integer else (lambda x: f"{x:g}")
        raise DatagenError(f"{name} {show(v)}{unit} is outside [{show(lo)}, {show(hi)}]{unit}")
    return v


def check_options(*, kind, n_panos, n_scenes, spacing_m, width, supersample, geodetic, origin, workers) -> dict:
    """synth_dataset's options, validated and normalised; bad ones raise DatagenError (one line)."""
    if kind not in SCENE_KINDS:
        raise DatagenError(f"unknown scene {kind!r}: expected one of {', '.join(SCENE_KINDS)}")
    n_panos = _number("n-panos", n_panos, 1, MAX_PANOS, integer=True)
    n_scenes = _number("n-scenes", n_scenes, 1, MAX_PANOS, integer=True)
    if n_scenes > n_panos:
        raise DatagenError(f"n-scenes {n_scenes} is above n-panos {n_panos} (every scene needs a panorama)")
    if geodetic and n_scenes > MAX_GEODETIC_SCENES:
        raise DatagenError(f"n-scenes {n_scenes} is outside [1, {MAX_GEODETIC_SCENES}] with geodetic (scenes sit "
                           f"{SCENE_SPACING_EAST_M:g} m apart on one flat plane; farther ones bend translations)")
    spacing_m = _number("spacing", spacing_m, *SPACING_RANGE_M, unit=" m")
    path_m = (-(-n_panos // n_scenes) - 1) * spacing_m
    if path_m > MAX_PATH_M:
        raise DatagenError(f"path of {path_m:g} m per scene (n-panos {n_panos} in {n_scenes} scene(s) at spacing "
                           f"{spacing_m:g} m) is above {MAX_PATH_M:g} m: add scenes or reduce the spacing")
    width = _number("width", width, 16, MAX_WIDTH, integer=True)
    if width % 2:
        raise DatagenError(f"width {width} must be even (height = width / 2)")
    supersample = _number("supersample", supersample, 1, MAX_SUPERSAMPLE, integer=True)
    if width * supersample > MAX_RAYS_PER_ROW:
        raise DatagenError(f"width x supersample {width} x {supersample} is above {MAX_RAYS_PER_ROW} rays per "
                           f"panorama row (memory and time grow with its square)")
    workers = check_workers(workers)
    try:
        lat0, lon0, alt0 = (float(v) for v in origin)
    except (TypeError, ValueError):
        raise DatagenError(f"origin {origin!r}: expected LAT, LON, ALT") from None
    g.check_geodetic(lat0, lon0, "origin")
    alt0 = _number("origin altitude", alt0, *ALT_RANGE_M, unit=" m")
    return dict(kind=kind, n_panos=n_panos, n_scenes=n_scenes, spacing_m=spacing_m, width=width,
                supersample=supersample, geodetic=bool(geodetic), origin=(lat0, lon0, alt0), workers=workers)


@locks.locks_output("out", command="synth", option="--out")
def synth_dataset(out, *, kind: str = "street", n_panos: int = 12, spacing_m: float = 3.0, width: int = 1024,
                  seed: int = 0, n_scenes: int = 2, geodetic: bool = False, origin=DEFAULT_ORIGIN,
                  supersample: int = 1, workers: int = 1, overwrite: bool = False) -> SynthSummary:
    """Render panoramas along paths through `n_scenes` procedural scenes; write DIR/catalog.csv.

    Bounds (bad values raise DatagenError before anything is written): n_panos in [1, 10000],
    n_scenes in [1, n_panos] (at most 10 with geodetic), spacing_m in [0.1, 100] with at most
    10 km of path per scene, width even in [16, 4096], supersample in [1, 8] with
    width x supersample <= 4096, workers >= 1, seed in [0, 2**63 - 1], origin lat in [-90, 90],
    lon in [-180, 180], alt in [-11000, 100000] m.
    """
    t0 = time.perf_counter()
    seed = seeding.check_seed(seed, "seed")
    o = check_options(kind=kind, n_panos=n_panos, n_scenes=n_scenes, spacing_m=spacing_m, width=width,
                      supersample=supersample, geodetic=geodetic, origin=origin, workers=workers)
    n_panos, n_scenes, spacing_m, width = o["n_panos"], o["n_scenes"], o["spacing_m"], o["width"]
    supersample, geodetic, origin = o["supersample"], o["geodetic"], o["origin"]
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
            if len(near_boxes(scene, g.enu_to_world(p), 0.3)):
                raise DatagenError(f"internal: camera at {tuple(p)} is inside an object of scene {scene_id}")
        for i in range(m):
            pano_id = f"{scene_id}_{i:03d}"
            rows.append((pano_id, f"panoramas/{pano_id}.jpg", scene_id, pos[i], head[i]))
            units.append((scenes[-1], tuple(pos[i]), float(head[i]), width, supersample))
    # a smaller earlier run must not leave panoramas the new catalog does not list
    storage.refuse_link(out / "panoramas")  # never delete through one
    keep = {Path(r[1]).name for r in rows}
    for name in storage.listdir(out / "panoramas"):
        if name.startswith("synth_") and name.endswith(".jpg") and name not in keep:
            storage.remove(out / "panoramas" / name)
    # one unit per panorama; the bytes do not depend on the worker count
    for r, jpg in zip(rows, map_units(_render_unit, units, o["workers"])):
        storage.write_bytes(out / r[1], jpg)
    storage.write_text(out / "synth.json", json.dumps(
        {"datagen_version": __version__, "kind": kind, "n_panos": n_panos, "spacing_m": spacing_m, "width": width,
         "seed": seed, "n_scenes": n_scenes, "supersample": supersample, "geodetic": geodetic,
         "origin": list(origin) if geodetic else None, "scenes": scenes}, indent=1, sort_keys=True) + "\n")
    storage.write_text(catalog, catalog_csv(rows, origin if geodetic else None))
    return SynthSummary(str(out), str(catalog), kind, n_panos, n_scenes, width, seed, geodetic,
                        time.perf_counter() - t0, scenes)


def catalog_csv(rows, origin=None) -> str:
    """catalog.csv text: ENU metres (x_m, y_m, z_m), or lat, lon, alt_m about `origin` (LAT, LON, ALT)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    if origin is not None:
        lat, lon, alt = g.enu_to_geodetic(np.array([r[3] for r in rows]), *origin)
        w.writerow(["pano_id", "path", "scene_id", "lat", "lon", "alt_m", "heading_deg"])
        for r, a, b, c in zip(rows, lat, lon, alt):
            w.writerow([r[0], r[1], r[2], f"{a:.10f}", f"{b:.10f}", f"{c:.4f}", f"{r[4]:.3f}"])
    else:
        w.writerow(["pano_id", "path", "scene_id", "x_m", "y_m", "z_m", "heading_deg"])
        for r in rows:
            w.writerow([r[0], r[1], r[2], f"{r[3][0]:.4f}", f"{r[3][1]:.4f}", f"{r[3][2]:.4f}", f"{r[4]:.3f}"])
    return buf.getvalue()
