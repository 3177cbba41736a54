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
"""
from __future__ import annotations

import math
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from datagen import geometry as geo
from datagen.sources.panorama import read_panorama
from datagen.views.perspective import PanoramaSampler

ROOT = Path(__file__).resolve().parents[1]
NONA = shutil.which("nona")
pytestmark = pytest.mark.skipif(NONA is None, reason="Hugin's nona is not on PATH (Debian: apt-get install hugin-tools)")

VIEWS = [  # yaw, pitch, roll, fov, width, height
    (0.0, 0.0, 0.0, 90.0, 256, 256),
    (37.0, 20.0, 0.0, 90.0, 256, 256),
    (-120.0, -30.0, 25.0, 90.0, 256, 256),
    (179.0, 10.0, -60.0, 90.0, 256, 256),   # across the seam, with roll
    (60.0, 80.0, 10.0, 90.0, 256, 256),     # over the pole
    (-75.0, 45.0, 0.0, 60.0, 240, 160),     # other fov and aspect
]
MIN_PSNR = 32.0
BORDER = 2


def sample_panoramas() -> list[Path]:
    shared = ROOT.parent / "shared" / "panoramas"
    folder = shared if shared.is_dir() else ROOT / "datagen" / "data" / "panoramas"
    return sorted(folder.glob("*.jpg"))


def hugin_angles(yaw: float, pitch: float, roll: float):
    """Hugin's (y, p, r) for the input panorama so that nona's output is our view."""
    m = geo.camera_to_panorama(yaw, pitch, roll).T
    y = math.degrees(math.atan2(m[0, 2], m[2, 2]))
    p = math.degrees(math.asin(-m[1, 2]))
    r = math.degrees(math.atan2(m[1, 0], m[1, 1]))
    return y, p, r


def nona_render(pano_png: Path, pano_shape, yaw, pitch, roll, fov, width, height, workdir: Path) -> np.ndarray:
    h, w = pano_shape[:2]
    y, p, r = hugin_angles(yaw, pitch, roll)
    pto = workdir / "view.pto"
    pto.write_text(
        f'p f0 w{width} h{height} v{fov!r} E0 R0 n"PNG"\n'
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


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = ((a.astype(np.float64) - b.astype(np.float64)) ** 2).mean()
    return float("inf") if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)


@pytest.mark.parametrize("path", sample_panoramas(), ids=lambda p: p.stem)
def test_crops_match_nona(path, tmp_path):
    pano = read_panorama(path)
    png = tmp_path / "pano.png"  # lossless, so both read exactly the same pixels
    cv2.imwrite(str(png), pano)
    for yaw, pitch, roll, fov, width, height in VIEWS:
        ref = nona_render(png, pano.shape, yaw, pitch, roll, fov, width, height, tmp_path)
        ours = PanoramaSampler(pano, width, height, fov).render(yaw, pitch, roll)
        inner = (slice(BORDER, -BORDER), slice(BORDER, -BORDER))
        value = psnr(ours[inner], ref[inner])
        assert value >= MIN_PSNR, (path.name, (yaw, pitch, roll, fov), value)


def test_hugin_angle_conversion_round_trips():
    """The conversion itself: M rebuilt from Hugin's angles is R_c2p^T (guards the Euler extraction)."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        yaw, pitch, roll = rng.uniform(-180, 180), rng.uniform(-89, 89), rng.uniform(-180, 180)
        y, p, r = hugin_angles(yaw, pitch, roll)
        m = geo.rot_y(y) @ geo.rot_x(p) @ geo.rot_z(r)
        assert np.allclose(m, geo.camera_to_panorama(yaw, pitch, roll).T, atol=1e-9)
