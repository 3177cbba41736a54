"""Which views of a panorama: the run's per-view distributions (`ViewSpec`) and one panorama's draws.

Every parameter has its own stream, seeded by (seed, pano_id, parameter), so a panorama's views
depend on nothing else (not the worker count, not the other panoramas) and changing one
parameter's distribution never moves another's values. Yaw and pitch keep the stream they always
had: yaw's n draws then pitch's, from (seed, pano_id); a yaw other than today's uniform on
[-180, 180) still takes those n draws (and discards them), then draws from a stream of its own.

A view's camera: the image is `size` pixels on its long side and size / aspect (rounded) on the
short side, portrait (taller than wide) with probability `portrait`; its lens is `lens` with the
parameters drawn from `lens_params`; its focal length gives the drawn fov across `fov_axis`
(`datagen.cameras.Camera.from_fov`, `fov_kind`). With lens_fit "shrink" a view whose corners fall
outside the lens's valid field is narrowed (a longer focal length) until they do not: GeoCalib's
rule for its radial crops; with "fill" those pixels are black.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from datagen import DatagenError
from datagen.runtime import seeding
from datagen.cameras import FOV_AXES, FOV_KINDS, Camera, camera_class
from datagen.views.distributions import Dist, parse_dist

LEGACY_YAW = Dist("uniform", (-180.0, 180.0))
LENS_FITS = ("fill", "shrink")
# Extra lens parameters that are not the model's own: k1_hat (GeoCalib's create_dataset_from_pano.py)
# is k1 in units of the focal length over the image height: k1 = k1_hat * fy / height.
ALIASES = {"radial": {"k1_hat": "k1"}}


@dataclass(frozen=True)
class ViewSpec:
    """The per-view distributions of a render, validated (`from_params` takes check_params's dict)."""

    size: int
    yaw: Dist
    pitch: Dist
    roll: Dist
    fov: Dist
    fov_axis: str
    fov_kind: str
    aspect: Dist
    portrait: float
    lens: str
    lens_params: tuple  # ((name, Dist), ...) in the model's order, aliases last
    lens_fit: str

    @classmethod
    def from_params(cls, p: dict) -> "ViewSpec":
        pitch = p.get("pitch")
        pitch = parse_dist(pitch, "pitch", lo=-90.0, hi=90.0) if pitch is not None else \
            Dist("uniform", (p["pitch_min"], p["pitch_max"])) if p["pitch_max"] > p["pitch_min"] else \
            Dist("constant", (p["pitch_min"],))
        yaw = p.get("yaw")
        lens = p.get("lens", "pinhole")
        return cls(size=p["size"], yaw=LEGACY_YAW if yaw is None else parse_dist(yaw, "yaw"),
                   pitch=pitch, roll=parse_dist(p.get("roll", 0.0), "roll", lo=-180.0, hi=180.0),
                   fov=parse_dist(p["fov"], "fov", lo=0.0, hi=360.0, lo_open=True, hi_open=True),
                   fov_axis=p.get("fov_axis", "horizontal"), fov_kind=p.get("fov_kind", "image"),
                   aspect=parse_dist(p.get("aspect", 1.0), "aspect", lo=1.0),
                   portrait=float(p.get("portrait", 0.0)), lens=lens,
                   lens_params=tuple((k, parse_dist(v, f"lens parameter {k}")) for k, v in
                                     (p.get("lens_params") or {}).items()),
                   lens_fit=p.get("lens_fit", "fill"))

    @property
    def is_default(self) -> bool:
        """One pinhole camera for every view (square, constant fov, no roll): today's fast path."""
        return (self.lens == "pinhole" and self.fov.is_constant and self.aspect.text == "1"
                and self.roll.text == "0")


def check_view_params(p: dict) -> dict:
    """Validate the view options of `p` (render's parameters) in place; returns the canonical
    values recorded in dataset.json: distributions as text, constants as numbers."""
    if p.get("pitch") is not None and (p["pitch_min"], p["pitch_max"]) != (-30.0, 30.0):
        raise DatagenError("give pitch as a distribution or as pitch-min/pitch-max, not both")
    if p.get("fov_axis", "horizontal") not in FOV_AXES:
        raise DatagenError(f"fov-axis {p['fov_axis']!r}: use {', '.join(FOV_AXES)}")
    if p.get("fov_kind", "image") not in FOV_KINDS:
        raise DatagenError(f"fov-kind {p['fov_kind']!r}: use {', '.join(FOV_KINDS)}")
    if p.get("lens_fit", "fill") not in LENS_FITS:
        raise DatagenError(f"lens-fit {p['lens_fit']!r}: use {', '.join(LENS_FITS)}")
    portrait = p.get("portrait", 0.0)
    if isinstance(portrait, bool) or not isinstance(portrait, (int, float)) or not 0.0 <= portrait <= 1.0:
        raise DatagenError(f"portrait must be a share in [0, 1], got {portrait!r}")
    cls = camera_class(p.get("lens", "pinhole"))
    params = _lens_param_dict(p.get("lens_params"))
    allowed = set(cls.PARAMS) | set(ALIASES.get(cls.model, {}))
    for name in params:
        if name not in allowed:
            raise DatagenError(f"lens parameter {name!r}: the {cls.model} camera takes "
                               f"{', '.join(sorted(allowed)) or 'none'}")
    for alias, target in ALIASES.get(cls.model, {}).items():
        if alias in params and target in params:
            raise DatagenError(f"lens parameters {alias} and {target}: give one of them")
        if alias in params and p.get("fov_kind", "image") != "focal":
            raise DatagenError(f"lens parameter {alias} scales with the pinhole focal length: it needs fov-kind focal")
    p["lens_params"] = params
    spec = ViewSpec.from_params(p)
    short = spec.size / spec.aspect.support[1]
    if short < 1.0:
        raise DatagenError(f"aspect {spec.aspect.text}: a {spec.size} px long side leaves under 1 px")
    _check_field(spec)
    return {"yaw": None if p.get("yaw") is None else spec.yaw.text,
            "pitch": None if p.get("pitch") is None else spec.pitch.text,
            "roll": _canon(spec.roll), "fov": _canon(spec.fov), "fov_axis": spec.fov_axis,
            "fov_kind": spec.fov_kind, "aspect": _canon(spec.aspect), "portrait": spec.portrait,
            "lens": spec.lens, "lens_params": {k: _canon(d) for k, d in spec.lens_params}, "lens_fit": spec.lens_fit}


def _canon(d: Dist):
    return float(d.values[0]) if d.is_constant else d.text


def _lens_param_dict(value) -> dict:
    """{name: spec}: from a mapping, or from 'name=spec' strings (the CLI's and TOML's form)."""
    if value is None:
        return {}
    if isinstance(value, dict):
        items = list(value.items())
    elif isinstance(value, (list, tuple)):
        items = []
        for item in value:
            if not isinstance(item, str) or "=" not in item:
                raise DatagenError(f"lens parameter {item!r}: write name=value, e.g. k1=uniform:-0.2:0.2")
            name, _, spec = item.partition("=")
            items.append((name.strip(), spec.strip()))
    else:
        raise DatagenError(f"lens parameters must be name=value strings, got {value!r}")
    out = {}
    for name, spec in items:
        if name in out:
            raise DatagenError(f"lens parameter {name!r} given twice")
        out[name] = spec
    return out


def _check_field(spec: ViewSpec) -> None:
    """Up front: the widest fov the distribution allows within the lens's valid field for every
    corner of the lens parameters' ranges (a combination inside that box that still fails is
    reported, naming the view, when it is drawn)."""
    cls = camera_class(spec.lens)
    hi = spec.fov.support[1]
    if spec.fov_kind == "focal":
        if hi >= 180.0:
            raise DatagenError(f"fov {spec.fov.text}: reaches {hi:g}, and fov-kind focal needs fov < 180")
        return
    ranges = dict(spec.lens_params)
    corners = [[]]
    for name in cls.PARAMS:
        lo_v, hi_v = ranges[name].support if name in ranges else (0.0, 0.0)
        corners = [c + [v] for c in corners for v in sorted({lo_v, hi_v})]
    for values in corners:
        probe = cls(8, 8, 1.0, 1.0, 3.5, 3.5, tuple(values))
        limit = 2.0 * math.degrees(probe.theta_max)
        if hi >= limit:
            shown = ", ".join(f"{n}={v:g}" for n, v in zip(cls.PARAMS, values))
            raise DatagenError(f"fov {spec.fov.text}: reaches {hi:g}, outside the {cls.model} camera's valid "
                               f"field (< {limit:.6g} degrees{' with ' + shown if shown else ''})")


@dataclass
class PanoramaViews:
    """One panorama's n views: angles (degrees) and cameras, and the drawn fov where it is exact."""

    yaw: np.ndarray
    pitch: np.ndarray
    roll: np.ndarray
    cameras: list
    hfov: list  # each camera's horizontal fov, degrees
    vfov: list


def _stream(seed: int, pano_id: str, name: str) -> np.random.Generator:
    return seeding.generator(seed, seeding.name_key(pano_id), seeding.tag_key(name))


def legacy_angles(seed: int, pano_id: str, n: int, pitch: Dist):
    """(yaw, pitch): the panorama's first stream, yaw uniform in [-180, 180) then pitch (the draws
    every earlier render made)."""
    rng = seeding.generator(seed, seeding.name_key(pano_id))  # one stream per panorama
    yaw = rng.uniform(-180.0, 180.0, n)
    return yaw, pitch.sample(rng, n)


def draw_views(spec: ViewSpec, seed: int, pano_id: str, n: int) -> PanoramaViews:
    yaw, pitch = legacy_angles(seed, pano_id, n, spec.pitch)
    if spec.yaw != LEGACY_YAW:
        yaw = spec.yaw.sample(_stream(seed, pano_id, "yaw"), n)
        out = (yaw < -180.0) | (yaw >= 180.0)
        yaw[out] = (yaw[out] + 180.0) % 360.0 - 180.0  # the manifest's range; in-range values untouched
    roll = spec.roll.sample(_stream(seed, pano_id, "roll"), n)
    if spec.is_default:
        fov = float(spec.fov.values[0])
        cam = camera_class(spec.lens).from_fov(spec.size, spec.size, fov, axis=spec.fov_axis, kind=spec.fov_kind)
        h, v = _fovs(cam, fov, spec)
        return PanoramaViews(yaw, pitch, roll, [cam] * n, [h] * n, [v] * n)
    fov = spec.fov.sample(_stream(seed, pano_id, "fov"), n)
    aspect = spec.aspect.sample(_stream(seed, pano_id, "aspect"), n)
    portrait = _stream(seed, pano_id, "portrait").uniform(0.0, 1.0, n) < spec.portrait
    params = {name: d.sample(_stream(seed, pano_id, f"lens:{name}"), n) for name, d in spec.lens_params}
    cls = camera_class(spec.lens)
    cameras, hfov, vfov, cache = [], [], [], {}
    for k in range(n):
        short = max(1, int(math.floor(spec.size / aspect[k] + 0.5)))
        w, h = (short, spec.size) if portrait[k] else (spec.size, short)
        values = tuple(float(params[name][k]) if name in params else 0.0 for name in cls.PARAMS)
        hat = {a: float(params[a][k]) for a in ALIASES.get(cls.model, {}) if a in params}
        key = (w, h, float(fov[k]), values, tuple(hat.items()))
        if key not in cache:
            cam = _camera(cls, spec, w, h, float(fov[k]), values, hat, pano_id, k)
            cache[key] = (cam, *_fovs(cam, float(fov[k]), spec))
        cam, hf, vf = cache[key]
        cameras.append(cam)
        hfov.append(hf)
        vfov.append(vf)
    return PanoramaViews(yaw, pitch, roll, cameras, hfov, vfov)


def _camera(cls, spec: ViewSpec, w: int, h: int, fov: float, values: tuple, hat: dict, pano_id: str,
            k: int) -> Camera:
    if hat:  # k1_hat: k1 in units of the pinhole focal length over the height (fov-kind focal)
        f = cls.from_fov(w, h, fov, axis=spec.fov_axis, kind="focal", params=values).fy
        names = list(cls.PARAMS)
        values = list(values)
        for alias, v in hat.items():
            values[names.index(ALIASES[cls.model][alias])] = v * f / h
        values = tuple(values)
    try:
        cam = cls.from_fov(w, h, fov, axis=spec.fov_axis, kind=spec.fov_kind, params=values)
    except DatagenError as e:
        raise DatagenError(f"panorama {pano_id!r}, view {k}: {e}") from None
    if spec.lens_fit == "shrink" and math.isfinite(cam.r_max):
        # the image corners (pixel edges, half the size from the centre) at the valid field's edge
        f_min = math.hypot(w / 2.0, h / 2.0 * cam.fx / cam.fy) / cam.r_max
        if cam.fx < f_min:
            cam = cam.with_focal(f_min)
    return cam


def _fovs(cam: Camera, drawn: float, spec: ViewSpec) -> tuple[float, float]:
    """(horizontal, vertical) image fov in degrees: the drawn value, exactly, on the axis it was
    drawn for (fov-kind image), the lens's figure otherwise."""
    if spec.fov_kind == "image" and not (spec.lens_fit == "shrink" and math.isfinite(cam.r_max)):
        if cam.width == cam.height and cam.fx == cam.fy and cam.cx == cam.cy:  # square: both the same
            return drawn, drawn
        axis = spec.fov_axis
        if axis == "long":
            axis = "horizontal" if cam.width >= cam.height else "vertical"
        return (drawn, cam.vfov_deg) if axis == "horizontal" else (cam.hfov_deg, drawn)
    return cam.hfov_deg, cam.vfov_deg
