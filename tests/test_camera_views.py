"""Crops through every lens model, any roll and aspect, against the float64 reference renderer
(tests/reference_renderer.py: its `Lens` is each model's definition inverted by bisection; it shares
no code with datagen): where each pixel sampled the panorama, whole-crop PSNR and sub-pixel
registration, the fill outside a lens's valid field.

Tolerances are 2-3x what the renderer measures (figures with each bound); a crop off by a quarter
of a source pixel, a flipped roll, swapped focal lengths or a wrong k1 sign fails them
(bench/mutants.py).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

import reference_renderer as ref
from conftest import sample_panorama_files
from datagen.cameras import Division, KannalaBrandt, Pinhole, Radial, Unified
from datagen.sources.panorama import read_panorama
from datagen.views.perspective import FILL, PanoramaSampler

# (name, camera class, params, width, height, fov, axis): every model, portrait and landscape, both fov axes
CAMERAS = [
    ("pinhole-landscape-vfov", Pinhole, (), 240, 160, 50.0, "vertical"),
    ("pinhole-portrait", Pinhole, (), 144, 256, 70.0, "long"),
    ("pinhole-wide", Pinhole, (), 200, 200, 130.0, "horizontal"),
    ("radial-barrel", Radial, (-0.12, 0.01), 256, 192, 90.0, "horizontal"),
    ("radial-pincushion", Radial, (0.15, 0.0), 192, 256, 70.0, "vertical"),
    ("division", Division, (-0.5,), 256, 256, 140.0, "horizontal"),
    ("kb-fisheye", KannalaBrandt, (0.02, -0.003, 0.0, 0.0), 256, 256, 190.0, "horizontal"),
    ("ucm", Unified, (0.8,), 240, 180, 160.0, "horizontal"),
    ("pinhole-nonsquare", Pinhole, (), 200, 150, (150.0, 115.0), None),  # (fx, fy): pixels taller than wide
    ("radial-nonsquare", Radial, (-0.1, 0.0), 150, 200, (110.0, 140.0), None),
]
REF_MODEL = {Pinhole: "pinhole", Radial: "radial", Division: "division", KannalaBrandt: "kb", Unified: "ucm"}
VIEWS = [  # (yaw, pitch, roll), (heading, pano pitch, pano roll)
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ((37.0, 20.0, 30.0), (0.0, 0.0, 0.0)),
    ((-120.0, -35.0, -45.0), (0.0, 0.0, 0.0)),
    ((179.0, 10.0, 90.0), (0.0, 0.0, 0.0)),     # across the seam, on its side
    ((60.0, 75.0, 10.0), (0.0, 0.0, 0.0)),      # near the zenith
    ((15.0, -5.0, 170.0), (30.0, 8.0, -6.0)),   # upside down, tilted panorama
]


def make(case):
    name, cls, params, w, h, fov, axis = case
    if axis is None:  # given focal lengths
        fx, fy = fov
        return (cls(w, h, fx, fy, (w - 1) / 2, (h - 1) / 2, params),
                ref.Lens(REF_MODEL[cls], params, f=fx, fy=fy, width=w, height=h))
    return cls.from_fov(w, h, fov, axis=axis, params=params), ref.lens_for_fov(REF_MODEL[cls], params, w, h, fov, axis)


def angle(a, b):
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1))


# worst angle between where a crop of the direction panorama sampled and the reference lens's ray,
# in level pixels, over VIEWS (either map rule); measured: pinhole 0.032-0.040 (the wide one 0.061
# with the measured coarse maps), radial 0.041-0.042, division 0.033, kb 0.017, ucm 0.032,
# non-square pixels 0.050 (cv2.remap's 1/32 px positions, cv2's atan2, the coarse map's error).
# A quarter source pixel is 0.25.
DIRECTION_TOL = {"pinhole-landscape-vfov": 0.1, "pinhole-portrait": 0.1, "pinhole-wide": 0.15,
                 "radial-barrel": 0.1, "radial-pincushion": 0.1, "division": 0.08, "kb-fisheye": 0.045,
                 "ucm": 0.08, "pinhole-nonsquare": 0.12, "radial-nonsquare": 0.12}


@pytest.mark.parametrize("case", CAMERAS, ids=lambda c: c[0])
@pytest.mark.parametrize("coarse_check", [False, True], ids=["bound", "checked"])
def test_sampled_directions_match_the_reference_lens(case, coarse_check):
    cam, lens = make(case)
    s = PanoramaSampler(ref.direction_panorama(1024), camera=cam, coarse_check=coarse_check)
    want_rays, valid = lens.pixel_rays()
    worst = 0.0
    for view, pano in VIEWS:
        got = s.render(*view, heading_deg=pano[0], pano_pitch_deg=pano[1], pano_roll_deg=pano[2], camera=cam)
        got = got.astype(np.float64)
        want = want_rays @ ref.camera_to_panorama(*view, *pano).T
        assert (np.all(got == FILL, axis=-1) == ~valid).all()  # filled exactly where the lens sees nothing
        err = angle(got[valid], want[valid])
        worst = max(worst, float(err.max() * s.level_shape_for(cam)[1] / (2 * np.pi)))
    assert worst < DIRECTION_TOL[case[0]], worst


# crop -> (min PSNR dB, max shift px) against the reference renderer on the textured panorama, over
# VIEWS; measured >= 56.4 dB (kb, ucm; 57.9 the others) and <= 0.0058 px for every camera. The
# reference lens with its principal point a quarter pixel off reads 38.1-38.5 dB and 0.25 px.
TEXTURED_MIN_PSNR, TEXTURED_MAX_SHIFT = 52.4, 0.015  # 2.5x the MSE, 2.6x the shift


@pytest.fixture(scope="module")
def textured():
    return ref.textured_panorama()


@pytest.mark.parametrize("case", CAMERAS, ids=lambda c: c[0])
def test_textured_crops_match_the_reference(case, textured):
    cam, lens = make(case)
    s = PanoramaSampler(textured, camera=cam, coarse_check=True)
    level = s.level_shape_for(cam)[1]
    for view, pano in VIEWS:
        kw = dict(heading_deg=pano[0], pano_pitch_deg=pano[1], pano_roll_deg=pano[2])
        ours = s.render(*view, camera=cam, **kw)
        oracle = ref.render_lens(textured, lens, *view, level_width=level, **kw)
        value, shift = ref.psnr(ours, oracle), math.hypot(*ref.registration(oracle, ours))
        assert value >= TEXTURED_MIN_PSNR and shift <= TEXTURED_MAX_SHIFT, (view, round(value, 2), round(shift, 4))


# the five shared samples through three of the lenses; measured >= 54.05 dB, <= 0.0104 px
SAMPLE_MIN_PSNR, SAMPLE_MAX_SHIFT = 50.0, 0.025


@pytest.mark.parametrize("path", sample_panorama_files(), ids=lambda p: p.stem)
def test_sample_panorama_crops_through_lenses_match_the_reference(path):
    pano = read_panorama(path)
    for case in (CAMERAS[1], CAMERAS[3], CAMERAS[6]):
        cam, lens = make(case)
        s = PanoramaSampler(pano, camera=cam, coarse_check=True)
        for view, tilt in VIEWS[1::2]:
            ours = s.render(*view, camera=cam)
            oracle = ref.render_lens(pano, lens, *view, level_width=s.level_shape_for(cam)[1])
            value, shift = ref.psnr(ours, oracle), math.hypot(*ref.registration(oracle, ours))
            assert value >= SAMPLE_MIN_PSNR and shift <= SAMPLE_MAX_SHIFT, (case[0], view, round(value, 2), round(shift, 4))


def test_pixels_outside_the_valid_field_are_filled():
    """A barrel radial lens whose focal length leaves the image corners past the fold: those pixels
    are FILL and exactly the reference lens's invalid ones; the rest is picture."""
    cam = Radial.from_fov(256, 256, 100.0, kind="focal", params=(-0.3, 0.0))
    lens = ref.Lens("radial", (-0.3, 0.0), f=cam.fx, width=256, height=256)
    img = ref.textured_panorama(512)
    crop = PanoramaSampler(img, camera=cam).render(20.0, 10.0, 15.0, camera=cam)
    _, valid = lens.pixel_rays()
    assert 0.2 < (~valid).mean() < 0.9
    assert (crop[~valid] == FILL).all() and (crop[valid].max(axis=-1) > 0).mean() > 0.99


def test_default_camera_is_the_pinhole_path():
    """The sampler's default (width, height, fov) and the same Pinhole given as a camera cut the same bytes,
    and a view's own camera overrides the sampler's."""
    img = ref.textured_panorama(512)
    a = PanoramaSampler(img, 200, 120, 60.0)
    cam = Pinhole.from_fov(200, 120, 60.0)
    b = PanoramaSampler(img, camera=Pinhole.from_fov(64, 64, 90.0))
    for view in ((10.0, 5.0, 0.0), (100.0, 60.0, 20.0)):
        assert np.array_equal(a.render(*view), b.render(*view, camera=cam))
    assert b.render(0.0, 0.0).shape == (64, 64, 3)


def test_measured_coarse_maps_stay_within_the_bound():
    """With coarse_check (every non-default render) a wide pinhole's views that the curvature bound
    sends to the per-pixel map take a coarse one (every 4 or 2 pixels) when its error measured at
    the cells' centres is small -- and the sampled directions stay as accurate. Measured on 40 random
    views (a third near a pole, half rolled, some of tilted panoramas) at 120 deg: 1 coarse map by
    the bound alone, 19 with the check; worst direction error 0.082 and 0.084 level px."""
    cam = Pinhole.from_fov(256, 256, 120.0)
    counts, worst = [], []
    for check in (False, True):
        s = PanoramaSampler(ref.direction_panorama(1024), camera=cam, coarse_check=check)
        worst.append(max(ref.sampled_direction_error_px(s, view, pano) for view, pano in ref.random_views(40, 11)))
        counts.append(s.coarse_views)
    assert counts[1] >= counts[0] + 10, counts
    assert max(worst) < 0.2, worst
