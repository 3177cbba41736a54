"""One panorama's views: their angles and ids, the crops as JPEG samples with their JSON members,
and the manifest columns -- decode once, then cut, encode and describe every view."""
from __future__ import annotations

import json
import math
import zlib

import numpy as np

from datagen import DatagenError, seeding
from datagen.geometry import world_to_camera, wrap_deg
from datagen.shards.layout import VIEW_JSON_FIELDS, VIEW_SCHEMA
from datagen.sources.catalog import Panorama
from datagen.sources.panorama import check_resolution, needed_width, probe_panorama, read_panorama
from datagen.views.perspective import PanoramaSampler

_encode_str = json.encoder.encode_basestring_ascii  # what json.dumps uses for str (ensure_ascii)
# The fields that differ from view to view; every other JSON field is the panorama's or the run's.
PER_VIEW = ("view_id", "yaw_deg", "pitch_deg", "world_yaw_deg", "rotation")


def draw_views(seed: int, pano_id: str, n: int, pitch_min: float, pitch_max: float):
    """(yaw, pitch) in degrees: yaw uniform in [-180, 180), pitch uniform in [pitch_min, pitch_max]."""
    rng = seeding.generator(seed, seeding.name_key(pano_id))  # one stream per panorama
    yaw = rng.uniform(-180.0, 180.0, n)
    pitch = rng.uniform(pitch_min, pitch_max, n) if pitch_max > pitch_min else np.full(n, float(pitch_min))
    return yaw, pitch


def view_ids(key: str, n: int) -> list[str]:
    digits = max(4, len(str(n - 1)))
    return [f"{key}_{k:0{digits}d}" for k in range(n)]


NAN_AS_NULL = ("east_m", "north_m", "up_m")  # a panorama without a position


def _json_value(name: str, v) -> str:
    """One value as json.dumps(separators=(",", ":"), allow_nan=False) writes it."""
    if isinstance(v, str):
        return _encode_str(v)
    if isinstance(v, (bool, np.bool_)) or v is None:
        raise TypeError(f"{name}: unexpected JSON value {v!r}")
    if isinstance(v, (int, np.integer)):
        return int.__repr__(int(v))
    f = float(v)
    if math.isnan(f) and name in NAN_AS_NULL:
        return "null"
    if not math.isfinite(f):
        raise ValueError(f"{name}: out of range float value {f!r} in a view's JSON")
    return float.__repr__(f)


class ViewJson:
    """The views' JSON members of one panorama, byte for byte what json.dumps(separators=(",", ":"))
    writes for the VIEW_JSON_FIELDS: the constant fields are encoded once, the per-view ones
    (id, angles, rotation) spliced in -- a quarter of json.dumps's time, the hot path of a render."""

    def __init__(self, constants: dict):
        self._pieces: list[str] = []
        text = "{"
        for i, name in enumerate(VIEW_JSON_FIELDS):
            text += ("," if i else "") + _encode_str(name) + ":"
            if name in PER_VIEW:
                self._pieces.append(text)
                text = ""
            else:
                text += _json_value(name, constants[name])
        self._end = text + "}"
        order = [n for n in VIEW_JSON_FIELDS if n in PER_VIEW]
        if order != list(PER_VIEW):  # pragma: no cover - the splice below follows PER_VIEW's order
            raise AssertionError(f"VIEW_JSON_FIELDS order changed: {order}")

    def encode(self, view_id: str, yaw: float, pitch: float, world_yaw: float, rotation: list[float]) -> bytes:
        r = float.__repr__
        a, b, c, d, e = self._pieces
        return (f"{a}{_encode_str(view_id)}{b}{r(yaw)}{c}{r(pitch)}{d}{r(world_yaw)}{e}"
                f"[{','.join(map(r, rotation))}]{self._end}").encode()


def render_panorama(p: Panorama, data: bytes, params: dict, allow_small: bool = False):
    """Decode `data` (the panorama's file) once, cut every view; returns the samples
    [(view_id, {"jpg", "json"})] and the manifest columns of its views (crc32: zlib.crc32 of each
    JPEG; without shard/offset/size)."""
    import cv2

    size, fov, n = params["size"], params["fov"], params["views_per_pano"]
    if not allow_small:  # (checked up front too; the file may have changed since)
        head = probe_panorama(data, name=p.path)
        check_resolution(p.path, head.width, head.height, size, fov)
    equi = read_panorama(data, name=p.path, min_width=needed_width(size, fov))
    sampler = PanoramaSampler(equi, size, size, fov)
    yaw, pitch = draw_views(params["seed"], p.pano_id, n, params["pitch_min"], params["pitch_max"])
    world_yaw = wrap_deg(p.heading_deg + yaw)
    rot = world_to_camera(world_yaw, pitch, 0.0).reshape(n, 9)
    ids = view_ids(p.key, n)
    yaw_l, pitch_l, world_l, rot_l = yaw.tolist(), pitch.tolist(), world_yaw.tolist(), rot.tolist()
    const = {"pano_id": p.pano_id, "scene_id": p.scene_id, "roll_deg": 0.0, "fov_deg": float(fov),
             "width": size, "height": size, "heading_deg": p.heading_deg, "pano_pitch_deg": p.pano_pitch_deg,
             "pano_roll_deg": p.pano_roll_deg, "east_m": p.east_m, "north_m": p.north_m, "up_m": p.up_m}
    meta = ViewJson(const)
    enc = [int(cv2.IMWRITE_JPEG_QUALITY), int(params["quality"])]
    render, imencode = sampler.render, cv2.imencode
    tilt = {"heading_deg": p.heading_deg, "pano_pitch_deg": p.pano_pitch_deg, "pano_roll_deg": p.pano_roll_deg}
    samples, crcs = [], []
    for k, vid in enumerate(ids):
        ok, jpg = imencode(".jpg", render(yaw_l[k], pitch_l[k], 0.0, **tilt), enc)
        if not ok:  # pragma: no cover - cv2 fails only on invalid arrays
            raise DatagenError(f"{p.path}: JPEG encoding failed for view {vid}")
        data = jpg.tobytes()
        crcs.append(zlib.crc32(data))  # what every reader by offset checks the bytes it got against
        samples.append((vid, {"jpg": data, "json": meta.encode(vid, yaw_l[k], pitch_l[k], world_l[k], rot_l[k])}))
    columns = {name: [const[name]] * n for name in const}
    columns.update(view_id=ids, yaw_deg=yaw_l, pitch_deg=pitch_l, world_yaw_deg=world_l, rotation=rot_l,
                   crc32=crcs)
    return samples, columns


def views_table(columns: list[dict], shard: str | None, places: list[tuple[int, int]]):
    """The views.parquet rows of one unit: its panoramas' columns end to end, plus where each
    view's JPEG sits in the shard ((offset, size) per view, in order)."""
    import pyarrow as pa

    data = {"shard": [shard] * len(places), "offset": [o for o, _ in places], "size": [s for _, s in places]}
    for name in VIEW_SCHEMA.names:
        if name not in data:
            data[name] = [v for c in columns for v in c[name]]
    return pa.Table.from_pydict({name: data[name] for name in VIEW_SCHEMA.names}, schema=VIEW_SCHEMA)
