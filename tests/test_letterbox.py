"""Mixed sizes to square (datagen.loader.letterbox): bytes and masks exact, intrinsics that follow
the pixels, sample cameras read from a pair JSON.

Crops of a real sample panorama through the renderer, in the in-the-wild code's resolutions
(256 x 192, 168, 144, 128, portrait and landscape), JPEG-encoded as a shard holds them and decoded
again. A letterboxed image is exactly the resized crop inside its mask and exactly 0 outside; the
mask is exactly where the image lands. A marker (a Gaussian spot at a known sub-pixel position,
the projection of a known ray) keeps its centroid where the letterboxed camera projects that ray:
INTER_AREA's whole-factor box average keeps centroids, so what is left is the spot's truncation
(measured 1.2e-9 px; bound 3.5e-9). A stretch by a factor that is not whole (256 x 144 to 128 x 128)
interpolates: measured 0.015 px, bound 0.045 (a K left unscaled, or off by half a pixel, is 0.5 px
or more).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from datagen import DatagenError
from datagen.cameras import KannalaBrandt, Pinhole
from datagen.loader.letterbox import (letterbox, letterbox_camera, letterbox_geometry, missing_camera_error,
                                      sample_camera, sample_gravity, stretch, stretch_camera)
from datagen.sources.panorama import read_panorama
from datagen.views.perspective import PanoramaSampler

PANORAMA = Path(__file__).resolve().parents[1] / "datagen" / "data" / "panoramas" / "city.jpg"
SIZES = [(256, 192), (256, 168), (256, 144), (256, 128), (192, 256), (128, 256), (256, 256)]
LETTERBOX_PX, STRETCH_PX = 3.5e-9, 0.045  # centroid vs the camera's projection (measured 1.2e-9, 0.015)


def crop(w: int, h: int) -> tuple[np.ndarray, Pinhole]:
    cam = Pinhole.from_fov(w, h, 90.0 if w >= h else 60.0)
    img = PanoramaSampler(read_panorama(PANORAMA), camera=cam).render(30.0, 10.0, 5.0, camera=cam)
    ok, data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return cv2.imdecode(data, cv2.IMREAD_COLOR), cam


@pytest.mark.parametrize("wh", SIZES, ids=[f"{w}x{h}" for w, h in SIZES])
@pytest.mark.parametrize("size", [256, 128])
def test_letterbox_bytes_and_mask_are_exact(wh, size):
    w, h = wh
    img, _ = crop(w, h)
    assert img.shape == (h, w, 3)
    out, mask = letterbox(img, size)
    assert out.shape == (size, size, 3) and mask.shape == (size, size) and out.dtype == np.uint8
    # the image lands in the middle, long side filling the square, offsets as the in-the-wild code's
    nw, nh = (size, h * size // w) if w >= h else (w * size // h, size)
    ox, oy = (size - nw) // 2, (size - nh) // 2
    assert letterbox_geometry(w, h, size) == (nw, nh, ox, oy)
    rows, cols = np.nonzero(mask)
    assert (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1) == (oy, oy + nh, ox, ox + nw)
    assert mask.sum() == nw * nh
    want = img if (nw, nh) == (w, h) else cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
    assert np.array_equal(out[oy:oy + nh, ox:ox + nw], want)
    assert not out[~mask].any()
    assert out[mask].any()  # (a crop of a real panorama: the valid part is not black)
    # stretch: today's square resize
    assert np.array_equal(stretch(img, size), img if size == w == h else
                          cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA))


def spot(w: int, h: int, u: float, v: float, sigma: float = 2.0) -> np.ndarray:
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * sigma * sigma))


def centroid(img: np.ndarray) -> tuple[float, float]:
    vv, uu = np.mgrid[: img.shape[0], : img.shape[1]]
    return float((img * uu).sum() / img.sum()), float((img * vv).sum() / img.sum())


@pytest.mark.parametrize("wh", [(256, 192), (256, 144), (128, 256), (256, 256)])
@pytest.mark.parametrize("size", [128, 256])
@pytest.mark.parametrize("model", ["pinhole", "kb"])
def test_intrinsics_follow_the_pixels(wh, size, model):
    w, h = wh
    cam = Pinhole.from_fov(w, h, 80.0) if model == "pinhole" else KannalaBrandt.from_fov(
        w, h, 150.0, params=(0.01, -0.002, 0.0, 0.0))
    ray = np.array([0.21, -0.13, 1.0])
    u, v, ok = cam.ray_to_pixel(ray)
    assert ok
    img = spot(w, h, float(u), float(v))
    for bound, out, c in ((LETTERBOX_PX, letterbox(img, size)[0], letterbox_camera(cam, size)),
                          (STRETCH_PX, stretch(img, size), stretch_camera(cam, size))):
        assert (c.width, c.height) == (size, size)
        got = centroid(out.astype(np.float64))
        uu, vv, ok2 = c.ray_to_pixel(ray)
        assert ok2
        assert abs(got[0] - uu) <= bound and abs(got[1] - vv) <= bound, (got, uu, vv)
        # the ray is the same ray: back through the new camera
        d, _ = c.pixel_to_ray(np.array(got[0]), np.array(got[1]))
        np.testing.assert_allclose(d, ray / np.linalg.norm(ray), atol=2 * bound / min(c.fx, c.fy))
    # K of the letterbox: fx, fy scaled alike, principal point moved by the offset
    nw, nh, ox, oy = letterbox_geometry(w, h, size)
    lb = letterbox_camera(cam, size)
    s = nw / w
    assert lb.fx == pytest.approx(cam.fx * s, rel=1e-15) and lb.fy == pytest.approx(cam.fy * nh / h, rel=1e-15)
    assert lb.cx == pytest.approx((cam.cx + 0.5) * s - 0.5 + ox, abs=1e-12)


def sample_meta(cam, k: int, gravity=(0.0, 1.0, 0.0)) -> dict:
    return {f"camera{k}_model": cam.model, f"fx{k}": cam.fx, f"fy{k}": cam.fy, f"cx{k}": cam.cx, f"cy{k}": cam.cy,
            f"camera{k}_params": list(cam.params), f"width{k}": cam.width, f"height{k}": cam.height,
            f"roll{k}_deg": 0.0, f"gravity{k}": list(gravity)}


def test_sample_cameras_from_a_pair_json():
    c1 = Pinhole.from_fov(256, 192, 70.0)
    c2 = KannalaBrandt.from_fov(192, 256, 150.0, params=(0.01, 0.0, 0.0, 0.0))
    meta = {**sample_meta(c1, 1), **sample_meta(c2, 2, (0.1, 0.99, 0.0)), "rel_yaw_bin": 3}
    assert sample_camera(meta, 1) == c1 and sample_camera(meta, 2) == c2
    np.testing.assert_array_equal(sample_gravity(meta, 2), [0.1, 0.99, 0.0])
    assert sample_camera({"rel_yaw_bin": 3}, 1) is None and sample_gravity({}, 1) is None
    bad = dict(meta)
    del bad["fy1"]
    with pytest.raises(DatagenError, match="lacks fy1"):
        sample_camera(bad, 1)
    with pytest.raises(DatagenError, match="width and height must be integers"):
        sample_camera({**meta, "width2": 192.5}, 2)
    with pytest.raises(DatagenError, match="fx, fy, cx, cy"):
        sample_camera({**meta, "fx1": "256"}, 1)
    with pytest.raises(DatagenError, match="fx must be positive"):
        sample_camera({**meta, "fx1": -1.0}, 1)
    with pytest.raises(DatagenError, match="3 finite numbers"):
        sample_gravity({"gravity1": [0.0, float("nan"), 1.0]}, 1)
    e = missing_camera_error("/data/set")
    assert "/data/set" in str(e) and "re-pair" in str(e) and "\n" not in str(e)
