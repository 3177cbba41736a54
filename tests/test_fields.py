"""Perspective Fields targets (datagen.cameras.fields) against an oracle that shares no code with
them: the reference lens (tests/reference_renderer.Lens) and the reference camera basis. The up
vector at a pixel is the direction in which the pixel's point moves when the 3-D point on its ray
is moved along the world's up: central finite differences of the reference projection of
d +- eps up, in float64. The latitude is the reference `lonlat` of the pixel's ray turned into the
world frame.

Measured (this file's cases): up vectors within 2.2e-9 rad of the oracle's (the finite
difference's own error at eps = 1e-5: round-off where the up direction is nearly along the ray),
latitudes within 5.1e-14 rad. Bounds at ~3x those.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

import reference_renderer as ref
from datagen import DatagenError
from datagen.cameras import Division, KannalaBrandt, Pinhole, Radial, Unified
from datagen.cameras.fields import perspective_fields, up_direction

UP_RAD, LAT_RAD = 7e-9, 1.5e-13
EPS = 1e-5  # (1e-4: truncation up to 8.5e-9 on the radial lens; 1e-6: round-off up to 3.4e-8)
WORLD_UP = np.array([0.0, -1.0, 0.0])  # frames have y down

CASES = [  # model, class, params, fov, size, (yaw, pitch, roll)
    ("pinhole", Pinhole, (), 90.0, (256, 256), (0, 0, 0)),
    ("pinhole", Pinhole, (), 60.0, (256, 144), (10, 35, 20)),
    ("pinhole", Pinhole, (), 110.0, (144, 256), (0, -40, -30)),
    ("radial", Radial, (-0.2, 0.05), 80.0, (256, 192), (0, 20, 15)),
    ("division", Division, (-0.4,), 150.0, (192, 256), (0, -25, 40)),
    ("kb", KannalaBrandt, (0.01, -0.002, 0.0003, 0.0), 190.0, (256, 256), (0, 60, 10)),
    ("ucm", Unified, (0.6,), 130.0, (256, 192), (0, -10, -45)),
]


def oracle(lens: ref.Lens, basis: np.ndarray, u: np.ndarray, v: np.ndarray):
    """(up (..., 2) unit, latitude (...) radians, valid) at continuous pixel positions (u, v)."""
    up = basis.T @ WORLD_UP  # the world's up in camera coordinates
    d, ok = lens.rays(u, v)
    pu, pv, _ = lens.project(d + EPS * up)
    mu, mv, _ = lens.project(d - EPS * up)
    du, dv = pu - mu, pv - mv
    n = np.hypot(du, dv)
    _, lat = ref.lonlat(d @ basis.T)
    return np.stack([du / n, dv / n], -1), np.radians(lat), ok


@pytest.mark.parametrize("case", CASES, ids=[f"{c[0]}-{c[3]:g}-{c[4][0]}x{c[4][1]}" for c in CASES])
def test_fields_match_finite_differences_of_the_reference(case):
    model, cls, params, fov, (w, h), view = case
    cam = cls.from_fov(w, h, fov, params=params)
    lens = ref.lens_for_fov(model, params, w, h, fov)
    basis = ref.camera_basis(*view)  # camera -> world
    gravity = basis.T @ np.array([0.0, 1.0, 0.0])  # world down in camera coordinates
    rng = np.random.default_rng(0)
    u, v = rng.uniform(-0.5, w - 0.5, 4000), rng.uniform(-0.5, h - 0.5, 4000)
    got = perspective_fields(cam, gravity, u, v)
    want_up, want_lat, ok = oracle(lens, basis, u + 0.5, v + 0.5)
    # the valid field: the same pixels, but for the few the two fields' edges split
    assert (got.valid != ok).mean() < 1e-3
    both = got.valid & ok
    assert both.sum() > 2000
    # an up vector that is defined away from the vertical: the finite difference is meaningful
    near_pole = np.abs(np.abs(want_lat) - math.pi / 2) < 1e-3
    use = both & ~near_pole
    cos = (got.up[use] * want_up[use]).sum(-1)
    sin = got.up[use, 0] * want_up[use, 1] - got.up[use, 1] * want_up[use, 0]
    err = np.abs(np.arctan2(sin, cos))
    assert err.max() <= UP_RAD, err.max()
    np.testing.assert_allclose(np.linalg.norm(got.up[use], axis=-1), 1.0, rtol=0, atol=1e-12)
    assert np.abs(got.latitude[both] - want_lat[both]).max() <= LAT_RAD
    assert np.isnan(got.latitude[~got.valid]).all() and np.isnan(got.up[~got.valid]).all()


@pytest.mark.parametrize("model,params", [("pinhole", ()), ("kb", (0.01, -0.002, 0.0, 0.0))])
def test_fields_with_non_square_pixels_and_an_off_centre_principal_point(model, params):
    w, h, fx, fy, cx, cy = 256, 192, 120.0, 150.0, 140.0, 80.0
    cls = Pinhole if model == "pinhole" else KannalaBrandt
    cam = cls(w, h, fx, fy, cx, cy, params)
    lens = ref.Lens(model, params, f=fx, fy=fy, width=w, height=h)
    lens.px, lens.py = cx + 0.5, cy + 0.5  # index convention + 1/2
    basis = ref.camera_basis(0, 25, 30)
    rng = np.random.default_rng(1)
    u, v = rng.uniform(-0.5, w - 0.5, 3000), rng.uniform(-0.5, h - 0.5, 3000)
    got = perspective_fields(cam, basis.T @ np.array([0.0, 1.0, 0.0]), u, v)
    want_up, want_lat, ok = oracle(lens, basis, u + 0.5, v + 0.5)
    use = got.valid & ok & ~(np.abs(np.abs(want_lat) - math.pi / 2) < 1e-3)
    assert use.sum() > 2500
    cos = (got.up[use] * want_up[use]).sum(-1)
    sin = got.up[use, 0] * want_up[use, 1] - got.up[use, 1] * want_up[use, 0]
    assert np.abs(np.arctan2(sin, cos)).max() <= UP_RAD
    assert np.abs(got.latitude[use] - want_lat[use]).max() <= LAT_RAD


def test_every_pixel_and_known_values():
    level = Pinhole.from_fov(64, 48, 90.0)
    f = perspective_fields(level, (0.0, 1.0, 0.0))
    assert f.up.shape == (48, 64, 2) and f.latitude.shape == (48, 64) and f.valid.all()
    # a level camera: the up vector points up the image on the centre column; latitude 0 on the
    # horizon row, + above it; the fields are mirror-symmetric left/right
    cx, cy = level.cx, level.cy
    col = perspective_fields(level, (0.0, 1.0, 0.0), np.full(5, cx), np.linspace(0, 47, 5))
    np.testing.assert_allclose(col.up, np.tile([0.0, -1.0], (5, 1)), atol=1e-15)
    row = perspective_fields(level, (0.0, 1.0, 0.0), np.linspace(0, 63, 5), np.full(5, cy))
    np.testing.assert_allclose(row.latitude, 0.0, atol=1e-15)
    assert (f.latitude[: int(cy)] > 0).all() and (f.latitude[int(cy) + 1:] < 0).all()
    np.testing.assert_allclose(f.up[:, ::-1, 0], -f.up[:, :, 0], atol=1e-14)
    # gravity leaning to the camera's right (+x): the up vector at the centre leans left, as much
    a = math.radians(20)
    rolled = perspective_fields(level, (math.sin(a), math.cos(a), 0.0), np.array([cx]), np.array([cy]))
    np.testing.assert_allclose(rolled.up[0], [-math.sin(a), -math.cos(a)], atol=1e-15)
    # looking straight up: latitude 90 at the centre, no up vector there
    zenith = perspective_fields(level, (0.0, 0.0, -1.0), np.array([cx]), np.array([cy]))
    assert zenith.latitude[0] == pytest.approx(math.pi / 2) and np.isnan(zenith.up[0]).all()


def test_bad_gravity_is_one_line():
    with pytest.raises(DatagenError, match="3 finite numbers"):
        up_direction((0.0, 1.0))
    with pytest.raises(DatagenError, match="no direction"):
        up_direction((0.0, 0.0, 0.0))
    with pytest.raises(DatagenError, match="3 finite numbers"):
        up_direction((0.0, math.nan, 1.0))
