"""The renderer: conventions on known points, agreement with an independent float64 reference
renderer (tests/reference_renderer.py) to a few hundredths of a pixel, seam and pole continuity,
no aliasing.

Tolerances are 2-3x what the correct renderer measures (bench/reference_figures.py prints the
figures); a renderer off by a quarter of a source pixel fails them.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

import reference_renderer as ref
from conftest import sample_panorama_files
from conftest import sample_panorama as sample_panorama_path
from datagen import DatagenError
from datagen import geometry as geo
from datagen.views import perspective
from datagen.sources.panorama import read_panorama
from datagen.views.perspective import PanoramaSampler, e2p

SIZE, FOV = 256, 90.0


def sample_panorama(name: str = "interior") -> np.ndarray:
    return read_panorama(sample_panorama_path(name))


def marker_panorama(lon: float, lat: float, width: int = 1024, sigma_px: float = 1.2) -> np.ndarray:
    """Black panorama with a small round spot centred exactly at (lon, lat).

    The spot is round on the sphere (its intensity falls with the angle to the centre), so
    near a pole it is wide in the panorama but still round, and centred, in any crop.
    """
    cos = ref.direction(*ref.pixel_centres(width)) @ ref.direction(lon, lat)
    ang = np.arccos(np.clip(cos, -1, 1))
    sigma = sigma_px * 2 * np.pi / width
    img = np.round(255 * np.exp(-(ang ** 2) / (2 * sigma ** 2))).astype(np.uint8)
    return np.dstack([img, img, img])


def centroid(img: np.ndarray):
    w = img[..., 0].astype(np.float64)
    assert w.sum() > 100, "marker not in the crop"
    ys, xs = np.mgrid[: w.shape[0], : w.shape[1]]
    return (w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()


def expected_pixel(lon, lat, yaw, pitch, roll, heading=0.0, pano_pitch=0.0, pano_roll=0.0):
    """Where the marker must land (index coordinates), from the reference's independent camera model."""
    d_cam = ref.camera_to_panorama(yaw, pitch, roll, heading, pano_pitch, pano_roll).T @ ref.direction(lon, lat)
    assert d_cam[2] > 0
    u, v = ref.project(d_cam, SIZE, SIZE, FOV)
    return float(u) - 0.5, float(v) - 0.5  # pixel i spans [i, i + 1): its index is i


# The correct renderer measures at most 0.08 px against the conventions (a blob away from the
# crop centre is stretched, so its centroid is not exactly its centre's image) and 0.025 px
# against the reference renderer's crop of the same marker (same stretch).
MARKER_TOL, MARKER_REF_TOL = 0.2, 0.06


# (lon, lat) of the marker; yaw, pitch, roll of the view; heading, pano pitch, pano roll
KNOWN_POINTS = [
    ((10, 20), (0, 0, 0), (0, 0, 0)),
    ((10, 20), (10, 20, 0), (0, 0, 0)),
    ((35, -5), (20, 10, 30), (0, 0, 0)),           # roll
    ((-20, 30), (-5, -10, -45), (0, 0, 0)),        # negative pitch and roll
    ((-170, 5), (175, 0, 20), (0, 0, 0)),          # across the +-180 seam
    ((60, 62), (40, 45, 10), (0, 0, 0)),           # high pitch (the per-pixel map path)
    ((100, 80), (90, 85, -30), (0, 0, 0)),         # next to the pole
    ((40, 10), (15, 5, 15), (30, 0, 0)),           # heading: world yaw 45, marker at world lon 70
    ((40, 10), (15, 5, 15), (30, 8, -6)),          # tilted panorama
    ((-120, -40), (-110, -35, 60), (-70, -12, 9)),  # everything at once
]


@pytest.mark.parametrize("marker,view,pano", KNOWN_POINTS)
def test_marker_lands_where_the_conventions_say(marker, view, pano):
    img = marker_panorama(*marker)
    yaw, pitch, roll = view
    heading, pp, pr = pano
    # the marker in panorama-frame coordinates is where a world-upright view must find it
    crop = PanoramaSampler(img, SIZE, SIZE, FOV).render(yaw, pitch, roll, heading_deg=heading,
                                                        pano_pitch_deg=pp, pano_roll_deg=pr)
    got = centroid(crop)
    want = expected_pixel(*marker, yaw, pitch, roll, heading, pp, pr)
    assert math.dist(got, want) < MARKER_TOL, (got, want)
    oracle = centroid(ref.render(img, yaw, pitch, roll, heading_deg=heading, pano_pitch_deg=pp, pano_roll_deg=pr))
    assert math.dist(got, oracle) < MARKER_REF_TOL, (got, oracle)


CENTRED_TOL = 0.03  # a marker the view looks straight at: measured within 0.011 px of the centre


def test_yaw_pitch_roll_move_content_as_the_conventions_say():
    c = (SIZE - 1) / 2
    s = PanoramaSampler(marker_panorama(10, 0), SIZE, SIZE, FOV)
    u, v = centroid(s.render(0, 0))
    assert u > c + 20 and abs(v - c) < CENTRED_TOL  # lon +10 is right of centre at yaw 0
    u, v = centroid(s.render(10, 0))
    assert abs(u - c) < CENTRED_TOL and abs(v - c) < CENTRED_TOL  # yaw + turns right: centred at yaw 10

    s = PanoramaSampler(marker_panorama(0, 10), SIZE, SIZE, FOV)
    u, v = centroid(s.render(0, 0))
    assert v < c - 20 and abs(u - c) < CENTRED_TOL  # lat +10 is above centre at pitch 0
    u, v = centroid(s.render(0, 10))
    assert abs(u - c) < CENTRED_TOL and abs(v - c) < CENTRED_TOL  # pitch + looks up
    u, v = centroid(s.render(0, 0, 30))
    assert u > c + 10 and v < c - 10             # roll +30: 12 o'clock moves towards 1 o'clock (clockwise)


def smooth_panorama(width: int = 1024, seed: int = 0) -> np.ndarray:
    """Random but smooth, continuous across the seam and over the poles (a sum of spherical waves)."""
    rng = np.random.default_rng(seed)
    d = ref.direction(*ref.pixel_centres(width))
    chans = []
    for _ in range(3):
        k = rng.normal(size=(6, 3)) * 4
        ph = rng.uniform(0, 2 * np.pi, 6)
        chans.append(sum(np.sin(d @ k[i] + ph[i]) for i in range(6)))
    img = np.dstack(chans)
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return np.round(img).astype(np.uint8)


def rolled(img: np.ndarray) -> np.ndarray:
    """The same panorama turned by half a turn: its longitude L shows the original's L - 180."""
    return np.roll(img, img.shape[1] // 2, axis=1)


@pytest.fixture(params=["wide", "one-turn"])
def source_mode(request, monkeypatch):
    """Both source layouts: two turns with a coarse map, and one turn (the layout of fine levels)."""
    if request.param == "one-turn":
        monkeypatch.setattr(perspective, "WIDE_MAX_WIDTH", 0)
    return request.param


def test_seam_view_equals_view_of_rolled_panorama(source_mode):
    for name, img in (("real", sample_panorama("city")), ("smooth", smooth_panorama())):
        a = PanoramaSampler(img).render(180.0, 5.0, 10.0)          # straddles the seam
        b = PanoramaSampler(rolled(img)).render(0.0, 5.0, 10.0)     # same content, seam far away
        diff = np.abs(a.astype(int) - b.astype(int))
        assert diff.mean() < 0.3 and diff.max() <= 3, (name, diff.mean(), diff.max())


def test_no_discontinuity_column_at_the_seam(source_mode):
    img = smooth_panorama()
    for yaw in (179.8, 180.0, 180.3):
        crop = PanoramaSampler(img).render(yaw, 0.0).astype(int)
        step = np.abs(np.diff(crop, axis=1)).max()  # largest jump between neighbouring columns
        ref = np.abs(np.diff(PanoramaSampler(img).render(yaw - 180.0, 0.0).astype(int), axis=1)).max()
        assert step <= ref + 2
    # a broken seam would show: plain remap of the unpadded panorama blends in black there
    bad = cv2.remap(img, *[m.astype(np.float32) for m in _naive_map(180.3, 0.0, img.shape[1])],
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT).astype(int)
    assert np.abs(np.diff(bad, axis=1)).max() > step + 20


def _naive_map(yaw, pitch, width):
    rays = geo.camera_rays(SIZE, SIZE, FOV) @ geo.camera_to_panorama(yaw, pitch).T
    lon, lat = geo.direction_to_lonlat(rays)
    return geo.lonlat_to_pixel(lon, lat, width, width // 2)


@pytest.mark.parametrize("pitch", [90.0, -90.0, 80.0, -75.0])
def test_pole_views_are_continuous(pitch, source_mode):
    img = smooth_panorama(seed=1)
    for yaw in (0.0, 37.0):
        a = PanoramaSampler(img).render(yaw, pitch)
        b = PanoramaSampler(rolled(img)).render(yaw + 180.0, pitch)
        diff = np.abs(a.astype(int) - b.astype(int))
        assert diff.mean() < 0.3 and diff.max() <= 3, (yaw, diff.mean(), diff.max())
        # smooth content stays smooth through the pole: no seam or pole artefact
        jumps = max(np.abs(np.diff(a.astype(int), axis=ax)).max() for ax in (0, 1))
        assert jumps <= 12


def test_pole_pixel_reads_across_the_pole():
    """An odd-sized zenith crop has a pixel centre exactly on the pole: half its bilinear taps lie
    beyond row 0, where the padding must continue with the opposite meridian (not black)."""
    img = smooth_panorama(seed=2)
    crop = PanoramaSampler(img, 255, 255).render(0.0, 90.0).astype(int)
    pole = img[0].astype(float).mean(axis=0)  # row 0 circles the pole: its mean is the pole's value
    assert np.abs(crop[127, 127] - pole).max() <= 4
    assert np.abs(np.diff(crop, axis=0)).max() <= 12 and np.abs(np.diff(crop, axis=1)).max() <= 12


def test_pad_panorama_wraps_and_crosses_the_poles():
    img = np.random.default_rng(0).integers(0, 255, (6, 12, 3), dtype=np.uint8)
    for lead, width in ((2, 16), (8, 28)):
        out = perspective.pad_panorama(img, 2, lead=lead, width=width)
        cols = (np.arange(width) - lead) % 12
        assert np.array_equal(out[2:8], img[:, cols])  # columns wrap round the seam
        for k in range(2):  # row -1-k is row k, half a turn away; likewise at the bottom
            assert np.array_equal(out[1 - k], img[k, (cols + 6) % 12])
            assert np.array_equal(out[8 + k], img[5 - k, (cols + 6) % 12])


def quadrant_panorama(width: int = 512) -> np.ndarray:
    colours = np.array([[0, 0, 255], [0, 255, 0], [255, 0, 0], [255, 255, 255]], np.uint8)  # BGR
    lon = (np.arange(width) + 0.5) / width * 360.0 - 180.0
    q = np.clip(((lon + 180) // 90).astype(int), 0, 3)
    return np.broadcast_to(colours[q][None], (width // 2, width, 3)).copy()


def test_zenith_and_nadir_views_show_the_four_quadrants():
    img = quadrant_panorama()
    red, green, blue, white = [0, 0, 255], [0, 255, 0], [255, 0, 0], [255, 255, 255]
    c, d = SIZE // 2, 40
    # looking up at yaw 0 the image's bottom is lon 0 (the forward direction) and its right lon +90
    up = PanoramaSampler(img).render(0.0, 90.0)
    assert up[c + d, c + d].tolist() == blue       # lon 0..90
    assert up[c - d, c + d].tolist() == white      # lon 90..180
    assert up[c - d, c - d].tolist() == red        # lon -180..-90
    assert up[c + d, c - d].tolist() == green      # lon -90..0
    # looking down the image's top is lon 0, right is still lon +90
    down = PanoramaSampler(img).render(0.0, -90.0)
    assert down[c - d, c + d].tolist() == blue
    assert down[c + d, c + d].tolist() == white
    assert down[c + d, c - d].tolist() == red
    assert down[c - d, c - d].tolist() == green


def test_fine_checkerboard_does_not_alias(monkeypatch):
    w = 8192
    yy, xx = np.ogrid[: w // 2, :w]
    board = np.where(((yy // 2) + (xx // 2)) % 2 == 0, 255, 0).astype(np.uint8)  # 2 px squares
    small = cv2.resize(board, (1024, 512), interpolation=cv2.INTER_AREA)
    views = [(0.0, 0.0, 0.0), (123.0, 25.0, 10.0), (-60.0, -40.0, 0.0)]
    fine_s, small_s = PanoramaSampler(board), PanoramaSampler(small)
    assert fine_s.level_shape[:2] == (512, 1024)  # picked the level a 256 px crop needs
    for view in views:
        fine, ref = fine_s.render(*view).astype(float), small_s.render(*view).astype(float)
        assert np.sqrt(((fine - ref) ** 2).mean()) < 2.0
        assert fine.std() < 2.0 and abs(fine.mean() - 127.5) < 2
    # contrast: sampling the full-resolution board directly aliases into strong moire
    monkeypatch.setattr(perspective, "pyramid_level", lambda equi, target: equi)
    naive = PanoramaSampler(board).render(*views[1]).astype(float)
    assert naive.std() > 40


# worst error measured (wide source with coarse map / one-turn source), in level pixels: cv2.remap
# quantises positions to 1/32 px, cv2's atan2 errs by ~1e-4 rad, the coarse map by <0.05 px
@pytest.mark.parametrize("width,height,fov,pano_width,coarse,tol", [(256, 256, 90.0, 1024, True, 0.13),   # 0.052
                                                                    (200, 120, 60.0, 2048, True, 0.2),    # 0.080
                                                                    (64, 64, 150.0, 512, False, 0.025)])  # 0.0096
def test_sampled_directions_match_the_reference_rays(width, height, fov, pano_width, coarse, tol, source_mode):
    s = PanoramaSampler(ref.direction_panorama(pano_width), width, height, fov)
    worst = 0.0
    for view, pano in ref.random_views(40, 3):
        # the rotation itself, against the reference's camera model built from the stated signs
        assert np.allclose(s.rotation(*view, *pano), ref.camera_to_panorama(*view, *pano), atol=1e-12)
        worst = max(worst, ref.sampled_direction_error_px(s, view, pano))
    assert worst < tol, worst
    if source_mode == "wide" and coarse:
        assert 0 < s.coarse_views < 40  # both map paths were checked
    else:  # a wide fov (or a one-turn source) always takes the per-pixel map
        assert s.coarse_views == 0


# --- whole crops against the reference renderer: PSNR and sub-pixel registration ---

def compare_with_reference(pano: np.ndarray, width: int, height: int, fov: float, views):
    """(PSNR dB, registration shift px) of each view's crop against the reference renderer's."""
    s = PanoramaSampler(pano, width, height, fov)
    out = []
    for view, tilt in views:
        kw = dict(heading_deg=tilt[0], pano_pitch_deg=tilt[1], pano_roll_deg=tilt[2])
        ours = s.render(*view, **kw)
        oracle = ref.render(pano, *view, width=width, height=height, fov_deg=fov, level_width=s.level_shape[1], **kw)
        out.append((ref.psnr(ours, oracle), math.hypot(*ref.registration(oracle, ours))))
    return out


SAMPLE_VIEWS = [  # (yaw, pitch, roll), (heading, pano pitch, pano roll)
    ((0, 0, 0), (0, 0, 0)),
    ((37, 20, 0), (0, 0, 0)),
    ((-120, -30, 25), (0, 0, 0)),
    ((179, 10, -60), (0, 0, 0)),        # across the seam, rolled
    ((60, 80, 10), (0, 0, 0)),          # over the zenith
    ((-75, 45, 0), (0, 0, 0)),
    ((10, -85, 30), (0, 0, 0)),         # over the nadir
    ((150, -10, -170), (0, 0, 0)),      # upside down
    ((90, 0, 0), (120, 0, 0)),          # heading only
    ((15, 5, 15), (30, 8, -6)),         # tilted panorama
    ((-110, -35, 60), (-70, -12, 9)),
    ((-30, 60, -20), (45, 15, 10)),
]
# crop -> (views, min PSNR dB, max shift px); measured on the five shared sample panoramas:
# 256 px: PSNR >= 53.3 dB, shift <= 0.012 px; 200x120: >= 54.1 dB, <= 0.022 px; 128 px (pyramid
# level): >= 50.6 dB, <= 0.023 px. A quarter-source-pixel shift gives PSNR 31-50 dB, shifts 0.2-0.3 px.
SAMPLE_CROPS = {"256px-90deg": ((256, 256, 90.0), SAMPLE_VIEWS, 49.5, 0.03),
                "200x120-60deg": ((200, 120, 60.0), SAMPLE_VIEWS[::2], 50.0, 0.055),
                "128px-90deg": ((128, 128, 90.0), SAMPLE_VIEWS[1::2], 46.5, 0.055)}


@pytest.mark.parametrize("crop", SAMPLE_CROPS)
@pytest.mark.parametrize("path", sample_panorama_files(), ids=lambda p: p.stem)
def test_sample_panorama_crops_match_the_reference(path, crop):
    (width, height, fov), views, min_psnr, max_shift = SAMPLE_CROPS[crop]
    got = compare_with_reference(read_panorama(path), width, height, fov, views)
    for (view, tilt), (value, shift) in zip(views, got):
        assert value >= min_psnr and shift <= max_shift, (path.name, view, tilt, round(value, 2), round(shift, 4))


@pytest.fixture(scope="module")
def textured():
    return ref.textured_panorama()


# crop -> (min PSNR dB, max shift px); measured over both source layouts: 256 px >= 57.9 dB,
# <= 0.004 px; 128 px >= 54.0 dB, <= 0.010 px; 200x120 >= 57.9 dB, <= 0.011 px; 64 px 150 deg
# >= 56.9 dB, <= 0.002 px. A quarter-source-pixel shift: <= 48 dB and >= 0.1 px.
TEXTURED_CROPS = {"256px-90deg": ((256, 256, 90.0), 54.0, 0.01),
                  "128px-90deg": ((128, 128, 90.0), 50.0, 0.025),
                  "200x120-60deg": ((200, 120, 60.0), 54.0, 0.03),
                  "64px-150deg": ((64, 64, 150.0), 53.0, 0.005)}


@pytest.mark.parametrize("crop", TEXTURED_CROPS)
def test_textured_panorama_crops_match_the_reference(crop, textured, source_mode):
    (width, height, fov), min_psnr, max_shift = TEXTURED_CROPS[crop]
    views = list(ref.random_views(12, 5))
    for (view, tilt), (value, shift) in zip(views, compare_with_reference(textured, width, height, fov, views)):
        assert value >= min_psnr and shift <= max_shift, (view, tilt, round(value, 2), round(shift, 4))


def test_registration_reads_a_known_quarter_pixel_shift(textured):
    """The measure has teeth: the reference crop with its pixel centres moved by +1/4 px (content
    moves left and up by 1/4 px) is read as (-0.25, -0.25) within 0.01 px (measured: 0.009)."""
    for view, tilt in list(ref.random_views(8, 7)):
        kw = dict(heading_deg=tilt[0], pano_pitch_deg=tilt[1], pano_roll_deg=tilt[2])
        a = ref.render(textured, *view, **kw)
        b = ref.render(textured, *view, centre=0.75, **kw)
        dx, dy = ref.registration(a, b)
        assert abs(dx + 0.25) < 0.02 and abs(dy + 0.25) < 0.02, (view, dx, dy)
        assert ref.psnr(a, b) < 45.0  # and PSNR alone sees it too


def test_real_panorama_crop_is_deterministic_and_shaped():
    img = sample_panorama()
    s = PanoramaSampler(img, 320, 200, 75.0)
    a = s.render(12.5, -7.0, 3.0)
    assert a.shape == (200, 320, 3) and a.dtype == np.uint8
    assert np.array_equal(a, s.render(12.5, -7.0, 3.0))
    assert np.array_equal(a, e2p(img, 12.5, -7.0, 3.0, fov_deg=75.0, width=320, height=200))


def test_channel_agnostic():
    img = smooth_panorama(512)
    bgr = PanoramaSampler(img, 64, 64).render(30, 10, 5)
    gray = PanoramaSampler(img[..., 1], 64, 64).render(30, 10, 5)
    one = PanoramaSampler(img[..., 1:2], 64, 64).render(30, 10, 5)
    four = PanoramaSampler(np.dstack([img, img[..., :1]]), 64, 64).render(30, 10, 5)
    flt = PanoramaSampler(img.astype(np.float32), 64, 64).render(30, 10, 5)
    assert gray.shape == (64, 64) and one.shape == (64, 64, 1) and four.shape == (64, 64, 4)
    assert np.array_equal(gray, bgr[..., 1]) and np.array_equal(one[..., 0], gray)
    assert np.array_equal(four[..., :3], bgr)
    assert flt.dtype == np.float32 and np.abs(flt - bgr).max() <= 1.0


@pytest.mark.parametrize("fov", [0.0, -10.0, 180.0, 200.0])
def test_fov_outside_open_interval_is_an_error(fov):
    with pytest.raises(DatagenError, match="fov"):
        PanoramaSampler(np.zeros((64, 128, 3), np.uint8), 32, 32, fov)


def test_bad_panorama_shape_is_an_error():
    with pytest.raises(DatagenError, match="2:1"):
        PanoramaSampler(np.zeros((64, 100, 3), np.uint8))


def test_per_view_rotation_equals_geometry():
    """geometry.camera_to_panorama_one (the renderer's scalar fast path) is camera_to_panorama."""
    rng = np.random.default_rng(7)
    for i in range(200):
        a = rng.uniform(-180, 180, 6) * np.array([1, 0.5, 1, 1, 0.5, 1])
        if i % 3 == 0:
            a[4:] = 0.0  # untilted: the shortcut Ry(h)^T Ry(h + yaw) = Ry(yaw)
        assert np.allclose(geo.camera_to_panorama_one(*a), geo.camera_to_panorama(*a), atol=1e-12)
