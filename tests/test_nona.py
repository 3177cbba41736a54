"""Crops agree with an independent reprojection: Hugin's `nona` (Debian package hugin-tools).

nona renders one input image into an output projection. Here the input is the panorama
(`i f4 v360`: equirectangular, 360 deg wide) and the output a rectilinear crop (`p f0`, hfov
= our fov), with Hugin's bilinear interpolator (`m i5`).

Hugin's angles place the *input image* in the output's frame: with yaw/pitch/roll Y, P, R the
image is rolled, then pitched, then yawed, M = Ry(Y) Rx(P) Rz(R) in our OpenCV axes (found
and checked with single-axis marker experiments: Hugin yaw +10 shows what our yaw -10 shows,
pitch +20 our pitch -20, roll +30 our roll +30). An output ray c samples the input at M^-1 c,
and our crop samples the panorama at R_c2p c, so M = R_c2p^T: Y, P and -R are that matrix's
yaw, pitch and roll in our camera_to_world convention (Ry(yaw) Rx(pitch) Rz(-roll)).
Hugin's pixel centres sit where ours do (a marker lands within 0.01 px), so no offset is needed.

Beyond the paper's camera: pinhole crops with vertical fov, portrait aspect and roll, and two
fisheyes nona renders exactly -- its equidistant full-frame fisheye (our kb with k = 0) and its
stereographic projection (our ucm with xi = 1) -- up to 240 degrees wide.

The view's rotation comes from the reference renderer's camera model (tests/reference_renderer.py),
not from datagen, so nona checks the renderer and the reference renderer independently: both agree
with it to a few thousandths of a pixel. Where nona is missing only the comparisons skip (the
reason shows in pytest's -ra summary); the conversion test runs everywhere.
"""
from __future__ import annotations

import math
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

import reference_renderer as ref
from conftest import sample_panorama_files
from datagen.cameras import KannalaBrandt, Pinhole, Unified
from datagen.sources.panorama import read_panorama
from datagen.views.perspective import PanoramaSampler

NONA = shutil.which("nona")
needs_nona = pytest.mark.skipif(NONA is None, reason="Hugin's nona is not on PATH, so the renderer was not "
                                "compared with it (Debian: apt-get install hugin-tools)")

VIEWS = [  # yaw, pitch, roll, fov, width, height
    (0.0, 0.0, 0.0, 90.0, 256, 256),
    (37.0, 20.0, 0.0, 90.0, 256, 256),
    (-120.0, -30.0, 25.0, 90.0, 256, 256),
    (179.0, 10.0, -60.0, 90.0, 256, 256),   # across the seam, with roll
    (60.0, 80.0, 10.0, 90.0, 256, 256),     # over the pole
    (-75.0, 45.0, 0.0, 60.0, 240, 160),     # other fov and aspect
]
# Measured on the five shared sample panoramas: ours vs nona PSNR >= 53.0 dB (54-66), registration
# <= 0.027 px; the reference renderer vs nona >= 58.9 dB, <= 0.005 px. Half a source pixel off
# gives <= 42 dB (shifts ~0.4 px), a quarter <= 47.2 dB (~0.2 px). Bounds at 2-3x (MSE for PSNR).
MIN_PSNR, MAX_SHIFT = 49.0, 0.06
REF_MIN_PSNR, REF_MAX_SHIFT = 55.0, 0.015
BORDER = 2


def rot(axis: int, deg: float) -> np.ndarray:
    """The right-handed rotation by `deg` about coordinate axis 0 (x), 1 (y) or 2 (z)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m = np.eye(3)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def hugin_angles(yaw: float, pitch: float, roll: float):
    """Hugin's (y, p, r) for the input panorama so that nona's output is our view."""
    m = ref.camera_to_panorama(yaw, pitch, roll).T
    y = math.degrees(math.atan2(m[0, 2], m[2, 2]))
    p = math.degrees(math.asin(-m[1, 2]))
    r = math.degrees(math.atan2(m[1, 0], m[1, 1]))
    return y, p, r


def nona_render(pano_png: Path, pano_shape, yaw, pitch, roll, fov, width, height, workdir: Path,
                projection: int = 0) -> np.ndarray:
    """nona's crop; `fov` is its horizontal fov and `projection` its p-line format (0 rectilinear,
    3 full-frame fisheye = equidistant, 4 stereographic)."""
    h, w = pano_shape[:2]
    y, p, r = hugin_angles(yaw, pitch, roll)
    pto = workdir / "view.pto"
    pto.write_text(
        f'p f{projection} w{width} h{height} v{fov!r} E0 R0 n"PNG"\n'
        "m i5\n"  # interpolator 5: bilinear
        f"i w{w} h{h} f4 v360 Ra0 Rb0 Rc0 Rd0 Re0 Eev0 Er1 Eb1 r{r!r} p{p!r} y{y!r} TrX0 TrY0 TrZ0 j0 "
        f'a0 b0 c0 d0 e0 g0 t0 Va1 Vb0 Vc0 Vd0 Vx0 Vy0 Vm0 n"{pano_png.name}"\n')
    out = workdir / "out"
    res = subprocess.run([NONA, "-m", "PNG", "-o", str(out), str(pto)], cwd=workdir,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    img = cv2.imread(str(out) + ".png", cv2.IMREAD_UNCHANGED)
    assert img is not None and img.shape[:2] == (height, width)
    assert (img[..., 3] == 255).all()  # nona covered every pixel
    return img[..., :3]


@needs_nona
@pytest.mark.parametrize("path", sample_panorama_files(), ids=lambda p: p.stem)
def test_crops_match_nona(path, tmp_path):
    pano = read_panorama(path)
    png = tmp_path / "pano.png"  # lossless, so both read exactly the same pixels
    cv2.imwrite(str(png), pano)
    inner = (slice(BORDER, -BORDER), slice(BORDER, -BORDER))
    for yaw, pitch, roll, fov, width, height in VIEWS:
        hugin = nona_render(png, pano.shape, yaw, pitch, roll, fov, width, height, tmp_path)[inner]
        ours = PanoramaSampler(pano, width, height, fov).render(yaw, pitch, roll)[inner]
        oracle = ref.render(pano, yaw, pitch, roll, width=width, height=height, fov_deg=fov)[inner]
        view = (path.name, (yaw, pitch, roll, fov, width, height))
        value, shift = ref.psnr(ours, hugin), math.hypot(*ref.registration(hugin, ours))
        assert value >= MIN_PSNR and shift <= MAX_SHIFT, (*view, round(value, 2), round(shift, 4))
        # the second oracle vouches for the first
        value, shift = ref.psnr(oracle, hugin), math.hypot(*ref.registration(hugin, oracle))
        assert value >= REF_MIN_PSNR and shift <= REF_MAX_SHIFT, ("reference", *view, round(value, 2), round(shift, 4))


# Pinhole cameras beyond the paper's, given to nona as its hfov: vertical fov, portrait, roll, wide.
# yaw, pitch, roll, camera; measured on the five samples: PSNR >= 54.0 dB, registration <= 0.0054 px
# (the bounds of VIEWS, set from its own measurements, apply).
CAMERA_VIEWS = [
    (20.0, 15.0, 35.0, Pinhole.from_fov(160, 240, 70.0, axis="vertical")),    # portrait, vertical fov, roll
    (-150.0, -40.0, -80.0, Pinhole.from_fov(256, 144, 60.0, axis="vertical")),  # 16:9, steep roll
    (100.0, 5.0, 180.0, Pinhole.from_fov(200, 200, 120.0)),                   # wide, upside down
]


@needs_nona
@pytest.mark.parametrize("path", sample_panorama_files(), ids=lambda p: p.stem)
def test_pinhole_cameras_with_roll_fov_and_aspect_match_nona(path, tmp_path):
    pano = read_panorama(path)
    png = tmp_path / "pano.png"
    cv2.imwrite(str(png), pano)
    inner = (slice(BORDER, -BORDER), slice(BORDER, -BORDER))
    for yaw, pitch, roll, cam in CAMERA_VIEWS:
        hugin = nona_render(png, pano.shape, yaw, pitch, roll, cam.hfov_deg, cam.width, cam.height, tmp_path)[inner]
        ours = PanoramaSampler(pano, camera=cam, coarse_check=True).render(yaw, pitch, roll, camera=cam)[inner]
        value, shift = ref.psnr(ours, hugin), math.hypot(*ref.registration(hugin, ours))
        assert value >= MIN_PSNR and shift <= MAX_SHIFT, (path.name, yaw, pitch, roll, cam, round(value, 2), round(shift, 4))


# Fisheyes nona renders exactly: its full-frame fisheye (p f3) is the equidistant r = f theta, our kb
# with k = 0; its stereographic (p f4) is r = 2 f tan(theta / 2), our ucm with xi = 1. nona samples
# its input at full resolution, so the panorama is first reduced to the pyramid level our sampler
# picks (512 wide for these crops) and both read that. Measured on the five samples: PSNR >=
# 58.4 dB, registration <= 0.0028 px; the kb crops with k1 = 0.01 instead of 0 read <= 33.1 dB.
FISHEYES = [
    (3, KannalaBrandt.from_fov(256, 256, 180.0, params=(0.0, 0.0, 0.0, 0.0)), (30.0, 10.0, 20.0)),
    (3, KannalaBrandt.from_fov(200, 150, 150.0, params=(0.0, 0.0, 0.0, 0.0)), (170.0, -60.0, 100.0)),
    (4, Unified.from_fov(256, 256, 180.0, params=(1.0,)), (-60.0, 30.0, -30.0)),
    (4, Unified.from_fov(240, 180, 240.0, params=(1.0,)), (90.0, 70.0, 0.0)),   # wider than a hemisphere
]
FISHEYE_MIN_PSNR, FISHEYE_MAX_SHIFT = 54.4, 0.008  # 2.5x the MSE, 2.9x the shift


@needs_nona
@pytest.mark.parametrize("path", sample_panorama_files(), ids=lambda p: p.stem)
def test_fisheyes_match_nona(path, tmp_path):
    full = read_panorama(path)
    pano = cv2.resize(full, (512, 256), interpolation=cv2.INTER_AREA)
    png = tmp_path / "pano.png"
    cv2.imwrite(str(png), pano)
    inner = (slice(BORDER, -BORDER), slice(BORDER, -BORDER))
    for projection, cam, (yaw, pitch, roll) in FISHEYES:
        s = PanoramaSampler(pano, camera=cam)
        assert s.level_shape_for(cam)[1] == 512  # nona and the sampler read the same pixels
        hugin = nona_render(png, pano.shape, yaw, pitch, roll, cam.hfov_deg, cam.width, cam.height, tmp_path,
                            projection)[inner]
        ours = s.render(yaw, pitch, roll, camera=cam)[inner]
        value, shift = ref.psnr(ours, hugin), math.hypot(*ref.registration(hugin, ours))
        assert value >= FISHEYE_MIN_PSNR and shift <= FISHEYE_MAX_SHIFT, (path.name, cam, round(value, 2), round(shift, 4))


def test_hugin_angle_conversion_round_trips():
    """The conversion itself: M rebuilt from Hugin's angles is R_c2p^T (guards the Euler extraction)."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        yaw, pitch, roll = rng.uniform(-180, 180), rng.uniform(-89, 89), rng.uniform(-180, 180)
        y, p, r = hugin_angles(yaw, pitch, roll)
        m = rot(1, y) @ rot(0, p) @ rot(2, r)
        assert np.allclose(m, ref.camera_to_panorama(yaw, pitch, roll).T, atol=1e-9)
