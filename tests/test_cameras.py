"""Lens models (datagen.cameras): both directions against each other and against the reference
lens (tests/reference_renderer.Lens: each model's definition, inverted by bisection, its valid field
found by scanning -- no code shared), known closed forms, the valid field, intrinsics from a fov.

Measured (this file's cases, bench-free: `python` over the same draws): project(unproject(p))
within 3.4e-10 px of p over every model's valid field (pixels up to 0.999 r_max, where the fold
amplifies round-off), unproject(project(d)) within 3.2e-14 rad of d; rays within 3.9e-15 rad of
the reference lens's, pixels within 2.2e-10 px of its projection. Bounds at ~3x those (the issue
asks 1e-6 px for the round trip; 1e-9 is what the code does, so that is what is held).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

import reference_renderer as ref
from datagen import DatagenError
from datagen.cameras import (CAMERA_MODELS, Division, KannalaBrandt, Pinhole, Radial, Unified, camera_from_dict,
                             solve_monotone)

ROUND_TRIP_PX, BACK_RAD = 1e-9, 1e-13
REF_RAD, REF_PX = 1.2e-14, 6e-10

# model, its class, parameter sets (from barely distorted to strong), an fov each can reach
CASES = [
    ("pinhole", Pinhole, [(), ()], [60.0, 120.0]),
    ("radial", Radial, [(-0.25, 0.0), (-0.2, 0.05), (0.1, -0.01), (0.3, 0.1)], [70.0, 80.0, 100.0, 110.0]),
    ("division", Division, [(-0.4,), (-1.2,), (0.2,), (0.05,)], [150.0, 200.0, 60.0, 90.0]),
    ("kb", KannalaBrandt, [(0.0, 0.0, 0.0, 0.0), (0.01, -0.002, 0.0003, 0.0), (-0.05, 0.004, 0.0, 0.0)],
     [180.0, 190.0, 150.0]),
    ("ucm", Unified, [(0.0,), (0.6,), (1.0,), (1.3,)], [100.0, 130.0, 200.0, 220.0]),
]
ALL = [(name, cls, p, fov) for name, cls, ps, fovs in CASES for p, fov in zip(ps, fovs)]


def angle(a, b):
    """Angle between unit vectors, exact for small angles (atan2 of |a x b| and a . b)."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1))


def cam_id(case):
    return f"{case[0]}{list(case[2])}"


def random_pixels_in_field(cam, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Pixels spread over the image and, where the valid field ends inside it, up to 0.999 of its edge."""
    u = rng.uniform(-0.5, cam.width - 0.5, n)
    v = rng.uniform(-0.5, cam.height - 0.5, n)
    if math.isfinite(cam.r_max):  # plus a ring hugging the edge of the valid field
        a = rng.uniform(0, 2 * np.pi, n)
        r = cam.r_max * rng.uniform(0.99, 0.999, n)
        u = np.concatenate([u, cam.cx + cam.fx * r * np.cos(a)])
        v = np.concatenate([v, cam.cy + cam.fy * r * np.sin(a)])
    return u, v


@pytest.mark.parametrize("case", ALL, ids=cam_id)
def test_project_unproject_round_trip(case):
    name, cls, params, fov = case
    rng = np.random.default_rng(1)
    for w, h in ((256, 256), (320, 180), (120, 200)):
        cam = cls.from_fov(w, h, fov, params=params)
        u, v = random_pixels_in_field(cam, 4000, rng)
        rays, valid = cam.pixel_to_ray(u, v)
        keep = valid & cam.in_image(u, v) | (valid & (np.hypot(*cam.normalized(u, v)) > 0.98 * cam.r_max))
        assert keep.sum() > 3000
        assert np.allclose(np.linalg.norm(rays[valid], axis=-1), 1.0, atol=1e-14)
        u2, v2, ok = cam.ray_to_pixel(rays[valid])
        assert ok.all()
        err = np.hypot(u2 - u[valid], v2 - v[valid]).max()
        assert err < ROUND_TRIP_PX, (name, params, err)
        # and rays -> pixels -> rays, over the valid field of directions
        th = rng.uniform(0, cam.theta_max * 0.999, 3000)
        az = rng.uniform(0, 2 * np.pi, 3000)
        d = np.stack([np.sin(th) * np.cos(az), np.sin(th) * np.sin(az), np.cos(th)], axis=-1)
        pu, pv, ok = cam.ray_to_pixel(d * rng.uniform(0.5, 3, (3000, 1)))  # any length
        assert ok.all()
        back, ok = cam.pixel_to_ray(pu, pv)
        assert ok.all() and angle(back, d).max() < BACK_RAD


@pytest.mark.parametrize("case", ALL, ids=cam_id)
def test_lens_matches_the_reference_lens(case):
    name, cls, params, fov = case
    rng = np.random.default_rng(2)
    w, h = 240, 180
    cam = cls.from_fov(w, h, fov, params=params)
    lens = ref.lens_for_fov(name, params, w, h, fov)
    assert abs(cam.fx - lens.fx) < 1e-9 * lens.fx
    assert abs(cam.theta_max - lens.theta_max) < 1e-7
    u, v = random_pixels_in_field(cam, 3000, rng)
    rays, valid = cam.pixel_to_ray(u, v)
    want, ok = lens.rays(u + 0.5, v + 0.5)  # the reference's pixel centres are at i + 1/2
    inside = valid & ok
    assert (valid == ok)[np.hypot(*cam.normalized(u, v)) < 0.99 * cam.r_max].all()
    assert angle(rays[inside], want[inside]).max() < REF_RAD
    d = want[inside]
    pu, pv, ok2 = cam.ray_to_pixel(d)
    qu, qv, ok3 = lens.project(d)
    assert ok2.all() and ok3.all()
    assert np.hypot(pu + 0.5 - qu, pv + 0.5 - qv).max() < REF_PX


def test_known_closed_forms():
    """Equidistant fisheye (kb, k = 0): r = theta; stereographic (ucm, xi = 1): r = 2 tan(theta/2) with
    fx = 2f; pinhole: r = tan theta; the centre pixel sees the optical axis."""
    th = np.linspace(0.01, 3.0, 50)
    kb = KannalaBrandt(101, 101, 40.0, 40.0, 50.0, 50.0, (0, 0, 0, 0))
    u, v, ok = kb.ray_to_pixel(np.stack([np.sin(th), 0 * th, np.cos(th)], -1))
    assert ok.all() and np.allclose(u - 50.0, 40.0 * th, atol=1e-12) and np.allclose(v, 50.0)
    ucm = Unified(101, 101, 40.0, 40.0, 50.0, 50.0, (1.0,))
    u, v, ok = ucm.ray_to_pixel(np.stack([0 * th, np.sin(th), np.cos(th)], -1))
    assert ok.all() and np.allclose(v - 50.0, 40.0 * np.tan(th / 2), atol=1e-10) and np.allclose(u, 50.0)
    for cls, p in ((Pinhole, ()), (Radial, (0.1, 0.01)), (Division, (-0.3,)), (KannalaBrandt, (0.1, 0, 0, 0)),
                   (Unified, (0.5,))):
        c = cls(64, 48, 30.0, 31.0, 31.5, 23.5, p)
        ray, ok = c.pixel_to_ray(31.5, 23.5)
        assert ok and np.allclose(ray, (0, 0, 1), atol=1e-15)
    pin = Pinhole(64, 48, 30.0, 20.0, 31.5, 23.5)
    ray, _ = pin.pixel_to_ray(31.5 + 30.0, 23.5 - 20.0)  # one focal length right, one up
    assert np.allclose(ray, np.array([1.0, -1.0, 1.0]) / math.sqrt(3), atol=1e-15)


def test_valid_field():
    # radial k1 < 0: the fold at t = 1 / sqrt(-3 k1) (dr/dt = 0); pixels beyond it have no ray
    rad = Radial(400, 400, 100.0, 100.0, 199.5, 199.5, (-0.25, 0.0))
    t_fold = 1 / math.sqrt(0.75)
    assert rad.theta_max == pytest.approx(math.atan(t_fold), abs=1e-14)
    assert rad.r_max == pytest.approx(t_fold * (1 - 0.25 * t_fold ** 2), abs=1e-14)
    r = np.array([0.5, 0.999, 1.001, 2.0]) * rad.r_max
    rays, ok = rad.pixel_to_ray(199.5 + 100 * r, 199.5)
    assert ok.tolist() == [True, True, False, False] and np.isnan(rays[2:]).all()
    assert not rad.all_pixels_valid()
    # rays beyond the field, or behind a pinhole, have no pixel
    u, v, ok = rad.ray_to_pixel([[math.tan(rad.theta_max + 0.01), 0, 1], [0, 0, 1], [0, 0, -1]])
    assert ok.tolist() == [False, True, False] and np.isnan(u[0])
    assert not Pinhole(8, 8, 4.0, 4.0, 3.5, 3.5).ray_to_pixel([1.0, 0.0, -0.01])[2]
    # division k1 > 0: r < 1/sqrt(k1); k1 <= 0: every pixel, up to 180 degrees
    div = Division(64, 64, 10.0, 10.0, 31.5, 31.5, (0.5,))
    assert div.r_max == pytest.approx(math.sqrt(2)) and div.theta_max == pytest.approx(math.atan(0.5 / math.sqrt(0.5)))
    assert Division(64, 64, 10.0, 10.0, 31.5, 31.5, (-0.5,)).all_pixels_valid()
    # ucm xi > 1: theta < acos(-1/xi), r < 1/sqrt(xi^2 - 1)
    ucm = Unified(64, 64, 10.0, 10.0, 31.5, 31.5, (2.0,))
    assert ucm.theta_max == pytest.approx(math.acos(-0.5)) and ucm.r_max == pytest.approx(1 / math.sqrt(3))
    # kb: the first fold of theta (1 + k1 theta^2) at theta^2 = -1 / (3 k1)
    kb = KannalaBrandt(64, 64, 10.0, 10.0, 31.5, 31.5, (-0.1, 0.0, 0.0, 0.0))
    assert kb.theta_max == pytest.approx(math.sqrt(1 / 0.3))


def test_from_fov_axes_and_kinds():
    c = Pinhole.from_fov(320, 200, 90.0)
    assert c.fx == c.fy == (320 / 2) / math.tan(math.radians(45)) and (c.cx, c.cy) == (159.5, 99.5)
    assert c.hfov_deg == pytest.approx(90.0, abs=1e-12)
    assert Pinhole.from_fov(320, 200, 60.0, axis="vertical").vfov_deg == pytest.approx(60.0, abs=1e-12)
    assert Pinhole.from_fov(200, 320, 60.0, axis="long").vfov_deg == pytest.approx(60.0, abs=1e-12)
    assert Pinhole.from_fov(320, 200, 60.0, axis="long").hfov_deg == pytest.approx(60.0, abs=1e-12)
    kb = KannalaBrandt.from_fov(256, 256, 200.0, params=(0.02, 0.0, 0.0, 0.0))
    assert kb.hfov_deg == pytest.approx(200.0, abs=1e-9) and kb.vfov_deg == pytest.approx(200.0, abs=1e-9)
    # kind focal: the pinhole's focal length whatever the lens
    r = Radial.from_fov(256, 192, 70.0, axis="vertical", kind="focal", params=(-0.1, 0.0))
    assert r.fy == pytest.approx(96 / math.tan(math.radians(35)), abs=1e-12)
    assert r.vfov_deg > 70.0  # barrel distortion (k1 < 0): the image's edge sees a wider angle
    for bad, match in (((Pinhole, 180.0, ()), "valid field"), ((Radial, 120.0, (-0.25, 0.0)), "valid field"),
                       ((Unified, 290.0, (1.3,)), "valid field"), ((Pinhole, 0.0, ()), "valid field")):
        cls, fov, params = bad
        with pytest.raises(DatagenError, match=match):
            cls.from_fov(64, 64, fov, params=params)
    with pytest.raises(DatagenError, match="axis"):
        Pinhole.from_fov(64, 64, 60.0, axis="diagonal")


def test_bad_cameras_are_one_line_errors():
    for args, match in (((0, 8, 1.0, 1.0, 0.0, 0.0), "width"), ((8, 8, -1.0, 1.0, 0.0, 0.0), "fx"),
                        ((8, 8, 1.0, 1.0, math.nan, 0.0), "cx")):
        with pytest.raises(DatagenError, match=match):
            Pinhole(*args)
    with pytest.raises(DatagenError, match="takes 2 parameter"):
        Radial(8, 8, 1.0, 1.0, 3.5, 3.5, (0.1,))
    with pytest.raises(DatagenError, match="xi must be >= 0"):
        Unified(8, 8, 1.0, 1.0, 3.5, 3.5, (-0.1,))
    with pytest.raises(DatagenError, match="camera model 'fisheye'"):
        camera_from_dict({"camera_model": "fisheye", "width": 8, "height": 8, "fx": 1, "fy": 1, "cx": 0, "cy": 0})


def test_manifest_round_trip_and_resize():
    for cls, p in ((Pinhole, ()), (Radial, (0.1, -0.02)), (Division, (-0.3,)), (KannalaBrandt, (0.1, 0, 0, 0.001)),
                   (Unified, (0.9,))):
        c = cls.from_fov(300, 200, 80.0, params=p)
        row = {**c.to_dict(), "width": c.width, "height": c.height}
        assert camera_from_dict(row) == c and set(CAMERA_MODELS) >= {row["camera_model"]}
        # resizing moves pixel edges: a point's continuous coordinate u + 1/2 scales with the size
        small = c.resized(150, 100)
        rays, _ = c.pixel_to_ray([10.0, 250.0], [7.0, 180.0])
        u, v, ok = small.ray_to_pixel(rays)
        assert ok.all() and np.allclose(u + 0.5, (np.array([10.0, 250.0]) + 0.5) / 2, atol=1e-9)
        assert np.allclose(v + 0.5, (np.array([7.0, 180.0]) + 0.5) / 2, atol=1e-9)


def test_newton_solver_is_safeguarded():
    """solve_monotone stays in its bracket where Newton would overshoot (a function flat near its top)
    and converges where the derivative vanishes at the bracket's end (a fold)."""
    g = lambda x: x * (1 - x * x / 3)  # noqa: E731  increasing on [0, 1], flat at 1
    dg = lambda x: 1 - x * x  # noqa: E731
    target = np.array([0.0, 1e-9, 0.3, 0.6, 2 / 3 - 1e-12, 2 / 3])
    x = solve_monotone(g, dg, target, 1.0)
    assert np.all((x >= 0) & (x <= 1)) and np.abs(g(x) - target).max() < 1e-15
    assert x[-1] == pytest.approx(1.0, abs=1e-7)
    # unbounded field: the bracket is found by doubling
    x = solve_monotone(lambda t: t ** 3 + t, lambda t: 3 * t * t + 1, np.array([0.5, 10.0, 1e6]), math.inf)
    assert np.allclose(x ** 3 + x, [0.5, 10.0, 1e6], rtol=1e-15)


# per-element parameters for the array path: from barely distorted to folds inside the image
MIXED = {
    "pinhole": lambda rng, n: np.zeros((n, 0)),
    "radial": lambda rng, n: np.column_stack([rng.uniform(-0.3, 0.15, n), rng.uniform(-0.03, 0.06, n)]),
    "division": lambda rng, n: rng.uniform(-1.2, 0.4, (n, 1)),
    "kb": lambda rng, n: np.column_stack([rng.uniform(-0.06, 0.06, n), rng.uniform(-6e-3, 6e-3, n),
                                          rng.uniform(-5e-4, 5e-4, n), rng.uniform(-5e-5, 5e-5, n)]),
    "ucm": lambda rng, n: rng.uniform(0.0, 1.6, (n, 1)),
}


@pytest.mark.parametrize("name", list(MIXED))
def test_array_path_is_the_camera_path(name):
    """The profile over per-element parameters (one array call for many cameras, as the overlap grid
    makes it) gives every camera what the Camera itself gives: its field, rays, pixels, radius,
    inverse and derivative, at pixels over the image and hugging the valid field's edge (where the
    Newton inverse leaves its plain steps for the bracketed ones, on a subset of the cameras)."""
    cls, rng, n, k = CAMERA_MODELS[name], np.random.default_rng(11), 60, 400
    params = MIXED[name](rng, n)
    w, h = 64, 48
    f, cx, cy = rng.uniform(12, 40, n), rng.uniform(25, 38, n), rng.uniform(18, 29, n)
    cams = [cls(w, h, f[i], f[i] * 1.02, cx[i], cy[i], tuple(params[i])) for i in range(n)]
    p = tuple(params[:, j][:, None] for j in range(params.shape[1]))
    field = cls.field_of(p)
    assert np.array_equal(np.broadcast_to(field[0], (n, 1))[:, 0], [c.theta_max for c in cams])
    assert np.array_equal(np.broadcast_to(field[1], (n, 1))[:, 0], [c.r_max for c in cams])
    u, v = rng.uniform(-0.5, w - 0.5, (n, k)), rng.uniform(-0.5, h - 0.5, (n, k))
    a = rng.uniform(0, 2 * np.pi, (n, k // 2))
    r_edge = np.where(np.isfinite(field[1]), field[1], 1.5) * rng.uniform(0.99, 0.9999, (n, k // 2))
    u[:, ::2], v[:, ::2] = cx[:, None] + f[:, None] * r_edge * np.cos(a), cy[:, None] + 1.02 * f[:, None] * r_edge * np.sin(a)
    rays, valid, _ = cls.rays_of(p, field, f[:, None], 1.02 * f[:, None], cx[:, None], cy[:, None], u, v)
    th = rng.uniform(0, 0.999, (n, k)) * np.broadcast_to(field[0], (n, 1))
    d = np.stack([np.sin(th) * np.cos(a.repeat(2, 1)), np.sin(th) * np.sin(a.repeat(2, 1)), np.cos(th)], -1)
    pu, pv, ok = cls.pixels_of(p, field, f[:, None], 1.02 * f[:, None], cx[:, None], cy[:, None], d)
    r = rng.uniform(0, 0.9999, (n, k)) * np.where(np.isfinite(field[1]), field[1], 3.0)
    theta = cls.theta_of(p, r, field[2])
    assert 0.1 < valid.mean() and (name == "pinhole" or valid.mean() < 1) and ok.all()
    err = 0.0
    for i, c in enumerate(cams):
        want, ok1 = c.pixel_to_ray(u[i], v[i])
        assert np.array_equal(ok1, valid[i])
        err = max(err, np.abs(want[ok1] - rays[i][ok1]).max(initial=0))
        qu, qv, _ = c.ray_to_pixel(d[i])
        err = max(err, np.abs(qu - pu[i]).max() / c.fx, np.abs(qv - pv[i]).max() / c.fx)
        err = max(err, np.abs(c.theta(r[i]) - theta[i]).max(), np.abs(c.radius(th[i]) - cls.radius_of(
            tuple(x[i] for x in p), th[i])).max())
        got = cls.dradius_of(p, th)[i]
        err = max(err, np.abs(c.dradius(th[i]) - got).max() / np.abs(got).max())
    assert err == 0.0, err  # the same formulas, elementwise: bit for bit (measured 0 for every model)
