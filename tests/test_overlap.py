"""Overlap as a fraction (datagen.cameras.overlap) against Monte-Carlo rays in float64 through the
reference lens (tests/reference_renderer.Lens: no code shared): uniform random points of image 1
(continuous pixel positions), their rays, rotated by R_rel, projected by the reference lens 2 and
counted where they land inside image 2 on a valid pixel. Rotations come from the reference's
camera_basis (what yaw, pitch, roll mean), R_rel = B2^T B1.

Measured (this file's draws): exact (pinhole) vs Monte Carlo within 1.32 Monte-Carlo sigmas
(sqrt(p (1 - p) / n)); the 32 x 32 grid vs exact over 3000 random pinhole pairs of mixed sizes and
fovs 30-120 deg: max 1.1e-3, mean 1.4e-4 (16: 4.6e-3 / 5.5e-4; 64: 2.8e-4 / 3.5e-5); the grid on
the other lenses vs Monte Carlo within 0.77 sigmas, and vs a 256 x 256 grid (60 random pairs per
model): max 1.1e-3 (kb), mean 1.5e-4. Bounds at ~3x those.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

import reference_renderer as ref
from datagen import DatagenError
from datagen.cameras import Division, KannalaBrandt, Pinhole, Radial, Unified
from datagen.cameras.overlap import Cameras, overlap_fraction, pair_overlaps

MC_SIGMAS = 3.5  # Monte-Carlo agreement, in its own standard deviations (measured: 1.32)
GRID_MAX, GRID_MEAN = 3e-3, 4e-4  # grid 32 vs exact (measured 1.1e-3, 1.4e-4)


def r_rel(a, b):
    """camera-1 -> camera-2 coordinates for views (yaw, pitch, roll) a and b of one panorama."""
    return ref.camera_basis(*b).T @ ref.camera_basis(*a)


def monte_carlo(l1: ref.Lens, l2: ref.Lens, r: np.ndarray, n: int, seed: int) -> tuple[float, float]:
    """(share of image 1's valid area inside image 2, its standard deviation)."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0.0, l1.width, n), rng.uniform(0.0, l1.height, n)
    d, ok = l1.rays(u, v)
    uu, vv, ok2 = l2.project(d @ r.T)
    inside = ok & ok2 & (uu >= 0) & (uu < l2.width) & (vv >= 0) & (vv < l2.height)
    p = inside.sum() / ok.sum()
    return float(p), math.sqrt(max(p * (1 - p), 1e-6) / ok.sum())


def one(cam) -> Cameras:
    return Cameras.from_cameras([cam])


# (w1, h1, fov1, w2, h2, fov2, view 1, view 2): mixed sizes, portrait and landscape, rolls, views far
# enough apart that camera 2's frustum reaches behind image 1's plane
PINHOLE_CASES = [
    (256, 256, 90.0, 256, 256, 90.0, (0, 0, 0), (30, 10, 0)),
    (256, 192, 90.0, 200, 256, 70.0, (0, 0, 0), (20, -15, 25)),
    (256, 144, 60.0, 128, 256, 110.0, (10, 5, -10), (-40, 20, 60)),
    (192, 256, 100.0, 256, 128, 45.0, (0, 30, 0), (75, 0, 0)),
    (256, 256, 120.0, 256, 256, 120.0, (0, 0, 0), (110, 0, 0)),
    (256, 168, 80.0, 256, 256, 90.0, (0, 0, 0), (0, 80, 30)),
    (128, 256, 30.0, 256, 256, 150.0, (0, 0, 0), (60, 0, 90)),
]


@pytest.mark.parametrize("case", PINHOLE_CASES)
def test_exact_pinhole_matches_monte_carlo_both_ways(case):
    w1, h1, f1, w2, h2, f2, a, b = case
    c1, c2 = Pinhole.from_fov(w1, h1, f1), Pinhole.from_fov(w2, h2, f2)
    l1, l2 = ref.lens_for_fov("pinhole", (), w1, h1, f1), ref.lens_for_fov("pinhole", (), w2, h2, f2)
    r = r_rel(a, b)
    fwd, back = pair_overlaps(one(c1), one(c2), r[None], method="exact")
    p1, s1 = monte_carlo(l1, l2, r, 400_000, 1)
    p2, s2 = monte_carlo(l2, l1, r.T, 400_000, 2)
    assert abs(fwd[0] - p1) <= MC_SIGMAS * s1, (fwd[0], p1, s1)
    assert abs(back[0] - p2) <= MC_SIGMAS * s2, (back[0], p2, s2)


def test_exact_with_an_off_centre_principal_point():
    c1 = Pinhole(256, 192, 150.0, 160.0, 100.0, 110.0)
    c2 = Pinhole(200, 200, 120.0, 120.0, 120.0, 80.0)
    l1 = ref.Lens("pinhole", (), f=150.0, fy=160.0, width=256, height=192)
    l2 = ref.Lens("pinhole", (), f=120.0, width=200, height=200)
    l1.px, l1.py, l2.px, l2.py = 100.5, 110.5, 120.5, 80.5  # index convention + 1/2
    r = r_rel((0, 0, 0), (35, -20, 15))
    got = overlap_fraction(one(c1), one(c2), r[None], method="exact")[0]
    p, s = monte_carlo(l1, l2, r, 400_000, 3)
    assert abs(got - p) <= MC_SIGMAS * s, (got, p, s)


def test_known_values_and_the_direction():
    big, small = Pinhole.from_fov(256, 256, 90.0), Pinhole.from_fov(64, 64, 30.0)
    eye = np.eye(3)[None]
    assert overlap_fraction(one(big), one(big), eye)[0] == pytest.approx(1.0, abs=1e-12)
    # the small view sits inside the big one: all of it is inside, the big one's centre share is not
    inner, outer = pair_overlaps(one(small), one(big), eye, method="exact")
    assert inner[0] == pytest.approx(1.0, abs=1e-12)
    share = (math.tan(math.radians(15)) / math.tan(math.radians(45))) ** 2
    assert outer[0] == pytest.approx(share, rel=1e-9)
    grid_in, grid_out = pair_overlaps(one(small), one(big), eye, method="grid")
    assert grid_in[0] == pytest.approx(1.0, abs=1e-12) and abs(grid_out[0] - share) <= GRID_MAX
    # opposite views share nothing, though the far frustum's planes cross image 1's plane
    back = r_rel((0, 0, 0), (180, 0, 0))
    assert overlap_fraction(one(big), one(big), back[None], method="exact")[0] == 0.0
    assert overlap_fraction(one(big), one(big), back[None], method="grid")[0] == 0.0
    # a 90-degree view and the same turned right by 45 degrees, on image 1's plane (x, y in [-1, 1]):
    # x >= 0 and |y| <= (1 + x) / sqrt(2), which reaches the top and bottom at x = sqrt(2) - 1
    s = math.sqrt(2) - 1
    share = 2 * ((s * s / 2 + s) / math.sqrt(2) + (1 - s)) / 4
    turned = r_rel((0, 0, 0), (45, 0, 0))[None]
    fwd, back = pair_overlaps(one(big), one(big), turned, method="exact")
    assert fwd[0] == pytest.approx(share, abs=1e-12) and back[0] == pytest.approx(share, abs=1e-12)


def test_grid_against_exact_on_many_pinhole_pairs():
    rng = np.random.default_rng(0)
    m = 400
    def draw():
        return Cameras.from_cameras([Pinhole.from_fov(int(w), int(h), float(f)) for w, h, f in
                                     zip(rng.choice([256, 192, 144], m), rng.choice([256, 168, 128], m),
                                         rng.uniform(30, 120, m))])
    c1, c2 = draw(), draw()
    r = np.stack([r_rel((0, 0, 0), tuple(x)) for x in rng.normal(0, [40, 25, 20], (m, 3))])
    exact = overlap_fraction(c1, c2, r, method="exact")
    grid = overlap_fraction(c1, c2, r, method="grid")
    assert ((exact > 0.05) & (exact < 0.95)).mean() > 0.5  # mostly partial overlaps: the edges matter
    err = np.abs(grid - exact)
    assert err.max() <= GRID_MAX and err.mean() <= GRID_MEAN, (err.max(), err.mean())
    # vectorised over pairs = one pair at a time
    k = [3, 77, 201]
    singles = [overlap_fraction(c1.take([i]), c2.take([i]), r[i][None], method="exact")[0] for i in k]
    np.testing.assert_allclose(exact[k], singles, rtol=0, atol=1e-15)


# (model, class, params, fov, view 2): every lens, fisheyes with black corners
LENS_CASES = [
    ("radial", Radial, (-0.2, 0.05), 80.0, (25, 10, 20)),
    ("division", Division, (-0.4,), 150.0, (70, 20, 0)),
    ("kb", KannalaBrandt, (0.01, -0.002, 0.0003, 0.0), 190.0, (100, -30, 40)),
    ("ucm", Unified, (0.6,), 130.0, (60, 0, -30)),
]


@pytest.mark.parametrize("case", LENS_CASES, ids=[c[0] for c in LENS_CASES])
def test_grid_on_every_lens_matches_monte_carlo(case):
    model, cls, params, fov, b = case
    cam1 = cls.from_fov(256, 192, fov, params=params)
    cam2 = cls.from_fov(192, 256, fov * 0.8, params=params)
    l1 = ref.lens_for_fov(model, params, 256, 192, fov)
    l2 = ref.lens_for_fov(model, params, 192, 256, fov * 0.8)
    r = r_rel((0, 0, 0), b)
    fwd, back = pair_overlaps(one(cam1), one(cam2), r[None], method="grid")
    for got, (la, lb, rr, seed) in ((fwd[0], (l1, l2, r, 4)), (back[0], (l2, l1, r.T, 5))):
        p, s = monte_carlo(la, lb, rr, 100_000, seed)
        assert 0.02 < p < 0.98
        assert abs(got - p) <= MC_SIGMAS * s, (got, p, s)


@pytest.mark.parametrize("case", LENS_CASES, ids=[c[0] for c in LENS_CASES])
def test_grid_converges_on_every_lens(case):
    model, cls, params, fov, _ = case
    rng = np.random.default_rng(7)
    m = 12
    c1 = Cameras.from_cameras([cls.from_fov(256, 192, fov, params=params)]).take(np.zeros(m, int))
    c2 = Cameras.from_cameras([cls.from_fov(192, 256, fov * 0.8, params=params)]).take(np.zeros(m, int))
    r = np.stack([r_rel((0, 0, 0), tuple(x)) for x in rng.normal(0, [50, 25, 20], (m, 3))])
    coarse, fine = overlap_fraction(c1, c2, r, method="grid"), overlap_fraction(c1, c2, r, method="grid", grid=256)
    assert ((fine > 0.02) & (fine < 0.98)).sum() >= m // 2
    err = np.abs(coarse - fine)
    assert err.max() <= GRID_MAX and err.mean() <= 3 * 1.5e-4, (err.max(), err.mean())


def test_mixed_lens_pair_and_the_auto_method():
    pin, kb = Pinhole.from_fov(256, 256, 90.0), KannalaBrandt.from_fov(256, 256, 180.0, params=(0, 0, 0, 0))
    eye = np.eye(3)[None]
    with pytest.raises(DatagenError, match="exact overlap is for pinhole"):
        overlap_fraction(one(pin), one(kb), eye, method="exact")
    # both models in one call is refused by Cameras; the pair (pinhole in a 180-degree fisheye) by grid
    assert overlap_fraction(one(pin), one(kb), eye)[0] == pytest.approx(1.0, abs=1e-12)
    l_pin, l_kb = ref.lens_for_fov("pinhole", (), 256, 256, 90.0), ref.lens_for_fov("kb", (0, 0, 0, 0), 256, 256, 180.0)
    p, s = monte_carlo(l_kb, l_pin, np.eye(3), 100_000, 6)
    got = overlap_fraction(one(kb), one(pin), eye)[0]
    assert abs(got - p) <= GRID_MAX + MC_SIGMAS * s, (got, p, s)


def test_per_camera_parameters_in_one_call():
    """Cameras of one model with every camera its own parameters and fov (per-view distributions),
    and pairs of two models, in one call: each pair's shares as when it is alone in its call, and
    against Monte Carlo through the reference lens (a parameter taken from another camera fails)."""
    rng = np.random.default_rng(21)
    m = 4
    sides = []
    for model, cls, draw, fovs in (("radial", Radial, lambda: (rng.uniform(-0.2, 0.0), rng.uniform(0.0, 0.03)), (60, 95)),
                                   ("kb", KannalaBrandt, lambda: (rng.uniform(-0.04, 0.04), rng.uniform(-4e-3, 4e-3),
                                                                  0.0, 0.0), (100, 190))):
        ps, fs = [draw() for _ in range(m)], rng.uniform(*fovs, m)
        sides.append((model, [cls.from_fov(160, 120, f, params=p) for p, f in zip(ps, fs)], ps, fs))
    r = np.stack([r_rel((0, 0, 0), tuple(x)) for x in rng.normal(0, [40, 20, 15], (m, 3))])
    (m1, cams1, p1, f1), (m2, cams2, p2, f2) = sides
    for a, b in ((cams1, cams1[::-1]), (cams2, cams2[::-1]), (cams1, cams2)):
        c1, c2 = Cameras.from_cameras(a), Cameras.from_cameras(b)
        fwd, back = pair_overlaps(c1, c2, r, method="grid")
        alone = [pair_overlaps(c1.take([i]), c2.take([i]), r[i][None], method="grid") for i in range(m)]
        np.testing.assert_array_equal(fwd, [x[0][0] for x in alone])
        np.testing.assert_array_equal(back, [x[1][0] for x in alone])
    # the mixed-model call against Monte Carlo, both ways
    partial = 0
    for i in range(m):
        l1, l2 = ref.lens_for_fov(m1, p1[i], 160, 120, f1[i]), ref.lens_for_fov(m2, p2[i], 160, 120, f2[i])
        for got, (la, lb, rr, seed) in ((fwd[i], (l1, l2, r[i], i)), (back[i], (l2, l1, r[i].T, 50 + i))):
            p, s = monte_carlo(la, lb, rr, 20_000, seed)
            partial += 0.02 < p < 0.98
            assert abs(got - p) <= GRID_MAX + MC_SIGMAS * s, (i, got, p, s)
    assert partial >= m


def test_bad_input_is_one_line():
    pin = Pinhole.from_fov(64, 64, 90.0)
    with pytest.raises(DatagenError, match="one lens model"):
        Cameras.from_cameras([pin, KannalaBrandt.from_fov(64, 64, 180.0, params=(0, 0, 0, 0))])
    with pytest.raises(DatagenError, match="r_rel of shape"):
        overlap_fraction(one(pin), one(pin), np.eye(3)[None].repeat(2, 0))
    with pytest.raises(DatagenError, match="not finite"):
        overlap_fraction(one(pin), one(pin), np.full((1, 3, 3), np.nan))
    with pytest.raises(DatagenError, match="overlap method"):
        overlap_fraction(one(pin), one(pin), np.eye(3), method="exactly")
    with pytest.raises(DatagenError, match="fx, fy must be positive"):
        Cameras.from_columns("pinhole", [64], [64], [-1.0], [1.0], [0.0], [0.0])
    with pytest.raises(DatagenError, match="parameter"):
        Cameras.from_columns("kb", [64], [64], [1.0], [1.0], [0.0], [0.0], [[0.1]])
