"""One panorama's views: their cameras, angles and ids, the crops as JPEG samples with their JSON
members, and the manifest columns -- draw the views, decode once, then cut, encode and describe every
view."""
from __future__ import annotations

import json
import math
import zlib

import numpy as np

from datagen import DatagenError
from datagen.geometry import gravity_in_camera, world_to_camera, wrap_deg
from datagen.shards.layout import VIEW_JSON_FIELDS, VIEW_SCHEMA
from datagen.sources.catalog import Panorama
from datagen.sources.panorama import check_resolution, needed_width, probe_panorama, read_panorama
from datagen.views.distributions import Dist
from datagen.views.draws import ViewSpec, legacy_angles
from datagen.views.draws import draw_views as draw_views_spec
from datagen.views.perspective import PanoramaSampler

_encode_str = json.encoder.encode_basestring_ascii  # what json.dumps uses for str (ensure_ascii)
# The fields that differ from view to view for every render; every other JSON field is the
# panorama's or the run's -- and with per-view cameras, CAMERA_FIELDS too.
PER_VIEW = ("view_id", "yaw_deg", "pitch_deg", "world_yaw_deg", "rotation", "gravity")
CAMERA_FIELDS = ("roll_deg", "fov_deg", "width", "height", "camera_model", "fx", "fy", "cx", "cy",
                 "camera_params", "vfov_deg")


def draw_views(seed: int, pano_id: str, n: int, pitch_min: float, pitch_max: float):
    """(yaw, pitch) in degrees: yaw uniform in [-180, 180), pitch uniform in [pitch_min, pitch_max]
    (the default views; `datagen.views.draws.draw_views` draws any ViewSpec)."""
    pitch = Dist("uniform", (pitch_min, pitch_max)) if pitch_max > pitch_min else Dist("constant", (pitch_min,))
    return legacy_angles(seed, pano_id, n, pitch)


def view_ids(key: str, n: int) -> list[str]:
    digits = max(4, len(str(n - 1)))
    return [f"{key}_{k:0{digits}d}" for k in range(n)]


NAN_AS_NULL = ("east_m", "north_m", "up_m")  # a panorama without a position


def _json_value(name: str, v) -> str:
    """One value as json.dumps(separators=(",", ":"), allow_nan=False) writes it."""
    if isinstance(v, str):
        return _encode_str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_json_value(name, x) for x in v) + "]"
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


def _floats(name: str, v) -> str:
    """A list of finite floats (rotation, gravity, lens parameters) as json.dumps writes it."""
    if not all(map(math.isfinite, v)):
        raise ValueError(f"{name}: out of range float value in a view's JSON ({v!r})")
    return "[" + ",".join(map(float.__repr__, v)) + "]"


class ViewJson:
    """The views' JSON members of one panorama, byte for byte what json.dumps(separators=(",", ":"))
    writes for the VIEW_JSON_FIELDS: the constant fields are encoded once, the per-view ones
    (`varying`, in VIEW_JSON_FIELDS order) spliced in -- a quarter of json.dumps's time, the hot
    path of a render."""

    def __init__(self, constants: dict, varying: tuple = PER_VIEW):
        self._pieces: list[str] = []
        self._format = []
        text = "{"
        for i, name in enumerate(VIEW_JSON_FIELDS):
            text += ("," if i else "") + _encode_str(name) + ":"
            if name in varying:
                self._pieces.append(text)
                self._format.append(_floats if name in ("rotation", "gravity", "camera_params") else _json_value)
                text = ""
            else:
                text += _json_value(name, constants[name])
        self._end = text + "}"
        self.varying = tuple(n for n in VIEW_JSON_FIELDS if n in varying)
        if len(self.varying) != len(varying):
            raise AssertionError(f"not view fields: {sorted(set(varying) - set(self.varying))}")
        self._names = list(zip(self._pieces, self._format, self.varying))

    def encode(self, *values) -> bytes:
        """The JSON of one view from its `varying` values, in that order (VIEW_JSON_FIELDS order)."""
        return ("".join([p + fmt(n, v) for (p, fmt, n), v in zip(self._names, values)]) + self._end).encode()


def render_panorama(p: Panorama, data: bytes, params: dict, allow_small: bool = False):
    """Decode `data` (the panorama's file) once, cut every view; returns the samples
    [(view_id, {"jpg", "json"})] and the manifest columns of its views (crc32: zlib.crc32 of each
    JPEG; without shard/offset/size)."""
    import cv2

    spec = ViewSpec.from_params(params)
    size, fov, n = params["size"], params["fov"], params["views_per_pano"]
    if not allow_small:  # (checked up front too; the file may have changed since)
        head = probe_panorama(data, name=p.path)
        check_resolution(p.path, head.width, head.height, size, widest_fov(spec))
    views = draw_views_spec(spec, params["seed"], p.pano_id, n)
    cams = views.cameras
    need = max(needed_width(c.width, h) for c, h in set(zip(cams, views.hfov)))
    equi = read_panorama(data, name=p.path, min_width=need)
    sampler = PanoramaSampler(equi, camera=cams[0], coarse_check=not spec.is_default, hfov_deg=views.hfov[0])
    world_yaw = wrap_deg(p.heading_deg + views.yaw)
    rot = world_to_camera(world_yaw, views.pitch, views.roll)
    grav = gravity_in_camera(rot).tolist()
    rot = rot.reshape(n, 9).tolist()
    ids = view_ids(p.key, n)
    yaw_l, pitch_l, world_l = views.yaw.tolist(), views.pitch.tolist(), world_yaw.tolist()
    camera_cols = {"roll_deg": views.roll.tolist(), "fov_deg": [float(h) for h in views.hfov],
                   "width": [c.width for c in cams], "height": [c.height for c in cams],
                   "camera_model": [c.model for c in cams], "fx": [c.fx for c in cams], "fy": [c.fy for c in cams],
                   "cx": [c.cx for c in cams], "cy": [c.cy for c in cams],
                   "camera_params": [list(c.params) for c in cams], "vfov_deg": [float(v) for v in views.vfov]}
    const = {"pano_id": p.pano_id, "scene_id": p.scene_id, "heading_deg": p.heading_deg,
             "pano_pitch_deg": p.pano_pitch_deg, "pano_roll_deg": p.pano_roll_deg, "east_m": p.east_m,
             "north_m": p.north_m, "up_m": p.up_m}
    one_camera = all(c is cams[0] for c in cams) and not any(views.roll)
    if one_camera:
        const.update({name: col[0] for name, col in camera_cols.items()})
    meta = ViewJson(const, PER_VIEW if one_camera else PER_VIEW + CAMERA_FIELDS)
    per_view = {"view_id": ids, "yaw_deg": yaw_l, "pitch_deg": pitch_l, "world_yaw_deg": world_l,
                "rotation": rot, "gravity": grav, **({} if one_camera else camera_cols)}
    json_cols = [per_view[name] for name in meta.varying]
    enc = [int(cv2.IMWRITE_JPEG_QUALITY), int(params["quality"])]
    render, imencode = sampler.render, cv2.imencode
    tilt = {"heading_deg": p.heading_deg, "pano_pitch_deg": p.pano_pitch_deg, "pano_roll_deg": p.pano_roll_deg}
    roll_l, hfov = views.roll.tolist(), views.hfov
    samples, crcs = [], []
    for k, vid in enumerate(ids):
        img = render(yaw_l[k], pitch_l[k], roll_l[k], camera=cams[k], hfov_deg=hfov[k], **tilt)
        ok, jpg = imencode(".jpg", img, enc)
        if not ok:  # pragma: no cover - cv2 fails only on invalid arrays
            raise DatagenError(f"{p.path}: JPEG encoding failed for view {vid}")
        data = jpg.tobytes()
        crcs.append(zlib.crc32(data))  # what every reader by offset checks the bytes it got against
        samples.append((vid, {"jpg": data, "json": meta.encode(*(col[k] for col in json_cols))}))
    columns = {name: [const[name]] * n for name in const if name not in camera_cols}
    columns.update(camera_cols)
    columns.update(view_id=ids, yaw_deg=yaw_l, pitch_deg=pitch_l, world_yaw_deg=world_l, rotation=rot, gravity=grav,
                   crc32=crcs)
    return samples, columns


def widest_fov(spec: ViewSpec) -> float:
    """The horizontal fov (degrees) that the resolution check uses: the drawn fov's largest value
    (the least demanding view; the check only refuses thumbnails)."""
    return spec.fov.support[1]


def views_table(columns: list[dict], shard: str | None, places: list[tuple[int, int]]):
    """The views.parquet rows of one unit: its panoramas' columns end to end, plus where each
    view's JPEG sits in the shard ((offset, size) per view, in order)."""
    import pyarrow as pa

    data = {"shard": [shard] * len(places), "offset": [o for o, _ in places], "size": [s for _, s in places]}
    for name in VIEW_SCHEMA.names:
        if name not in data:
            data[name] = [v for c in columns for v in c[name]]
    return pa.Table.from_pydict({name: data[name] for name in VIEW_SCHEMA.names}, schema=VIEW_SCHEMA)
