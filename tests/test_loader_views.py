"""PairLoader's resize=, intrinsics=, fields= on crafted pair shards of mixed-size views.

The views are crops of a real sample panorama through the renderer at the in-the-wild code's
resolutions (portrait and landscape), JPEG-encoded; each sample's JSON carries both views' cameras
and gravity under the names the pair stage will write (camera1_model, fx1, ..., gravity1). Checked:
the batch's images are, to the byte (uint8 after the [0, 1] scaling), the letterbox of each JPEG
decoded, the masks exactly where the image pixels land, K1/K2 the letterboxed cameras' (whose
agreement with the pixels tests/test_letterbox.py checks with a marker), the fields those of
datagen.cameras.fields for that camera (whose values tests/test_fields.py checks against an
oracle), NaN on the padding; a dataset without cameras asked for them stops with one line.
"""
from __future__ import annotations

import json
import zlib
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pytest
import torch

from datagen import DatagenError
from datagen.cameras import Pinhole
from datagen.cameras.fields import perspective_fields
from datagen.geometry import gravity_in_camera, world_to_camera
from datagen.loader import PairLoader
from datagen.loader.letterbox import letterbox, letterbox_camera, stretch_camera
from datagen.shards.manifest import write_table
from datagen.shards.tar import write_shard
from datagen.sources.panorama import read_panorama
from datagen.views.perspective import PanoramaSampler

PANORAMA = Path(__file__).resolve().parents[1] / "datagen" / "data" / "panoramas" / "courtyard.jpg"
SIZES = [(256, 192), (192, 256), (256, 144), (128, 256), (256, 168), (256, 256)]
S = 128


def _view(equi, w, h, yaw, pitch, roll):
    cam = Pinhole.from_fov(w, h, 90.0 if w >= h else 65.0)
    img = PanoramaSampler(equi, camera=cam).render(yaw, pitch, roll, camera=cam)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    gravity = gravity_in_camera(world_to_camera(np.float64(yaw), np.float64(pitch), np.float64(roll)))
    return buf.tobytes(), cam, np.asarray(gravity, np.float64).reshape(3)


def _camera_fields(cam, gravity, k):
    return {f"camera{k}_model": cam.model, f"fx{k}": cam.fx, f"fy{k}": cam.fy, f"cx{k}": cam.cx, f"cy{k}": cam.cy,
            f"camera{k}_params": list(cam.params), f"width{k}": cam.width, f"height{k}": cam.height,
            f"roll{k}_deg": 0.0, f"gravity{k}": gravity.tolist()}


def make_folder(root: Path, cameras: bool = True):
    equi = read_panorama(PANORAMA)
    samples, rows, truth = [], [], {}
    for i in range(len(SIZES)):
        (w1, h1), (w2, h2) = SIZES[i], SIZES[(i + 2) % len(SIZES)]
        jpg1, cam1, g1 = _view(equi, w1, h1, 30.0 * i, 10.0, 5.0 * i)
        jpg2, cam2, g2 = _view(equi, w2, h2, 30.0 * i + 40.0, -10.0, 0.0)
        pid = f"p{i:04d}"
        meta = {"pair_id": pid, "rel_yaw_bin": i, "pitch1_bin": 100, "pitch2_bin": 80, "rotation": np.eye(3).ravel().tolist(),
                "overlap": "large", "split": "train", "view1_crc32": zlib.crc32(jpg1), "view2_crc32": zlib.crc32(jpg2)}
        if cameras:
            meta.update(_camera_fields(cam1, g1, 1), **_camera_fields(cam2, g2, 2))
        samples.append((pid, {"img1.jpg": jpg1, "img2.jpg": jpg2, "json": json.dumps(meta).encode()}))
        rows.append({"pair_id": pid, "split": "train", "shard": "pairs/train-000000.tar", "index": i})
        truth[pid] = ((jpg1, cam1, g1), (jpg2, cam2, g2))
    write_shard(root / "pairs" / "train-000000.tar", samples)
    write_table(root / "pairs.parquet" / "part-00000.parquet", pa.Table.from_pylist(rows), kind="pairs")  # a folder of parts
    return root, truth


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return make_folder(tmp_path_factory.mktemp("views"))


def as_bgr_bytes(t) -> np.ndarray:
    """(3, S, S) float RGB in [0, 1] -> (S, S, 3) uint8 BGR."""
    x = np.round(t.numpy().transpose(1, 2, 0)[..., ::-1] * 255.0)
    return x.astype(np.uint8)


def loader(root, **kw):
    return PairLoader(root, batch_size=3, image_size=S, shuffle=False, num_workers=0, normalize=False, **kw)


def test_letterbox_intrinsics_and_fields(folder):
    root, truth = folder
    seen = 0
    for b in loader(root, resize="letterbox", intrinsics=True, fields=("up", "latitude")):
        assert b["mask1"].dtype == torch.bool and b["mask1"].shape == (3, S, S)
        assert b["K1"].shape == (3, 3, 3) and b["up1"].shape == (3, S, S, 2) and b["latitude2"].shape == (3, S, S)
        for j, pid in enumerate(b["pair_id"]):
            for k in (1, 2):
                jpg, cam, g = truth[pid][k - 1]
                want, mask = letterbox(cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR), S)
                assert np.array_equal(as_bgr_bytes(b[f"img{k}"][j]), want)
                assert np.array_equal(b[f"mask{k}"][j].numpy(), mask)
                lb = letterbox_camera(cam, S)
                np.testing.assert_array_equal(b[f"K{k}"][j].numpy(), lb.K.astype(np.float32))
                f = perspective_fields(lb, g)
                up, lat = b[f"up{k}"][j].numpy(), b[f"latitude{k}"][j].numpy()
                assert np.isnan(up[~mask]).all() and np.isnan(lat[~mask]).all()
                np.testing.assert_array_equal(up[mask], f.up[mask].astype(np.float32))
                np.testing.assert_array_equal(lat[mask], f.latitude[mask].astype(np.float32))
                assert np.isfinite(lat[mask]).all()  # a pinhole: every image pixel has a ray
            seen += 1
    assert seen == len(SIZES)


def test_stretch_with_intrinsics_is_todays_images(folder):
    root, truth = folder
    plain = list(loader(root))
    withk = list(loader(root, intrinsics=True))
    for a, b in zip(plain, withk):
        for k in ("img1", "img2", "rotation", "rel_yaw_bin"):
            assert np.array_equal(a[k].numpy(), b[k].numpy())
        assert "mask1" not in a and "K1" not in a and "mask1" not in b
        for j, pid in enumerate(b["pair_id"]):
            cam = truth[pid][0][1]
            np.testing.assert_array_equal(b["K1"][j].numpy(), stretch_camera(cam, S).K.astype(np.float32))


def test_a_dataset_without_cameras_asked_for_them_is_one_line(tmp_path):
    root, _ = make_folder(tmp_path, cameras=False)
    assert len(list(loader(root, resize="letterbox"))) == 2  # letterbox alone needs no camera
    for kw in ({"intrinsics": True}, {"fields": ("up",)}):
        with pytest.raises(DatagenError, match=r"carry no camera .*re-pair") as e:
            list(loader(root, **kw))
        assert str(root) in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(DatagenError, match=r"carry no camera") as e:
        list(PairLoader(root, batch_size=3, image_size=S, shuffle=False, num_workers=1, intrinsics=True))
    assert "\n" not in str(e.value)


def test_bad_options_are_one_line(folder):
    root, _ = folder
    with pytest.raises(DatagenError, match="resize='pad'"):
        loader(root, resize="pad")
    with pytest.raises(DatagenError, match="fields='horizon'"):
        loader(root, fields=("up", "horizon"))
