import json
import zlib

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from datagen import DatagenError
from datagen import geometry as geo
from datagen.training.baseline import _angles_of, estimate_rotation, kabsch, ransac_rotation, sift_baseline
from datagen.shards.manifest import write_table
from datagen.views.perspective import PanoramaSampler
from datagen.shards.tar import write_shard

from conftest import SAMPLE_PANORAMAS as PANOS

# (yaw1, pitch1, yaw2, pitch2): large-overlap views of one panorama (angles 10-35 deg)
VIEWS = [(0.0, 0.0, 20.0, 5.0), (-60.0, 10.0, -35.0, -5.0), (100.0, -8.0, 112.0, 12.0), (170.0, 0.0, -165.0, 3.0)]


def crops(name="courtyard", size=256, fov=90.0):
    equi = cv2.imread(str(PANOS / f"{name}.jpg"))
    s = PanoramaSampler(equi, size, size, fov)
    for y1, p1, y2, p2 in VIEWS:
        R = geo.relative_rotation(geo.world_to_camera(y1, p1), geo.world_to_camera(y2, p2))
        yield s.render(y1, p1), s.render(y2, p2), R, (geo.wrap_deg(y2 - y1), p1, p2)


def test_kabsch_and_ransac_recover_a_rotation_with_outliers():
    rng = np.random.default_rng(0)
    R = geo.rotation_from_labels(37.0, 10.0, -20.0)
    a = rng.standard_normal((60, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    np.testing.assert_allclose(kabsch(a[:2], a[:2] @ R.T), R, atol=1e-10)  # the 2-point minimal set
    b = a @ R.T
    b[:20] = rng.standard_normal((20, 3))  # a third of outliers
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    est, inl = ransac_rotation(a, b, np.deg2rad(0.5), seed=1)
    assert geo.rotation_error_deg(est, R) < 1e-6
    assert inl[20:].all() and inl[:20].sum() <= 1


def test_sift_recovers_rotation_of_large_overlap_same_panorama_pairs():
    K = geo.intrinsics(256, 256, 90.0)
    errs, angle_errs = [], []
    for img1, img2, R, angles in crops():
        assert geo.geodesic_deg(R) < 45
        r = estimate_rotation(img1, img2, K)
        assert r["R"] is not None and r["inliers"] >= 10
        errs.append(geo.rotation_error_deg(r["R"], R))
        angle_errs.append(np.abs(geo.wrap_deg(np.subtract(_angles_of(r["R"]), angles))).max())
    assert np.median(errs) < 2.0, errs
    assert np.median(angle_errs) < 2.0, angle_errs


def test_no_texture_is_a_failure_not_a_guess():
    flat = np.full((128, 128, 3), 127, np.uint8)
    r = estimate_rotation(flat, flat, geo.intrinsics(128, 128, 90.0))
    assert r["R"] is None and r["inliers"] == 0


def test_sift_baseline_over_a_data_folder(tmp_path):
    samples, rows = [], []
    blank = cv2.imencode(".jpg", np.full((256, 256, 3), 90, np.uint8))[1].tobytes()
    pairs = list(crops())[:2]
    for k, (img1, img2, R, (y, p1, p2)) in enumerate(pairs + [(None, None, np.eye(3), (0.0, 0.0, 0.0))]):
        enc = (lambda im: cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes())
        meta = {"pair_id": f"p{k}", "view1": f"v{k}a", "view2": f"v{k}b", "split": "test",
                "rotation": R.ravel().tolist(), "translation_m": 0.0, "overlap": "large",
                "rel_yaw_deg": y, "pitch1_deg": p1, "pitch2_deg": p2}
        imgs = {"img1.jpg": enc(img1) if img1 is not None else blank,
                "img2.jpg": enc(img2) if img2 is not None else blank}
        meta.update(view1_crc32=zlib.crc32(imgs["img1.jpg"]), view2_crc32=zlib.crc32(imgs["img2.jpg"]))
        samples.append((f"p{k}", {**imgs, "json": json.dumps(meta).encode()}))
        rows.append({"pair_id": f"p{k}", "split": "test", "shard": "pairs/test-000000.tar"})
    write_shard(tmp_path / "pairs" / "test-000000.tar", samples)
    (tmp_path / "pairs.parquet").mkdir()  # a folder of parts (manifests/pairs.md)
    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "pairs.parquet" / "part-00000.parquet")  # no format version
    with pytest.raises(DatagenError, match="not a datagen manifest"):
        sift_baseline(tmp_path)
    write_table(tmp_path / "pairs.parquet" / "part-00000.parquet", pa.Table.from_pylist(rows), kind="pairs")
    per_pair = {}
    t = sift_baseline(tmp_path, json_path=tmp_path / "sift.json", per_pair=per_pair)
    assert t["pairs"] == 3
    assert per_pair["pair_id"] == ["p0", "p1"]  # the successful pairs only
    for k, (_, _, R, _) in enumerate(pairs):
        trace_angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        assert per_pair["angle_deg"][k] == pytest.approx(trace_angle, abs=1e-6)
    assert np.median(per_pair["error_deg"]) == pytest.approx(t["rotation"]["large"]["median"])
    assert t["counts"]["large"] == {"success": 2, "failure": 1} and t["counts"]["none"]["success"] == 0
    assert t["rotation"]["large"]["n"] == 2 and t["rotation"]["large"]["median"] < 2.0
    assert json.loads((tmp_path / "sift.json").read_text())["counts"]["all"]["failure"] == 1
    with pytest.raises(DatagenError, match="no train pairs"):
        sift_baseline(tmp_path, split="train")
    # another pair's picture under p1's labels: the crc32 its JSON records says so, one line
    samples[1][1]["img1.jpg"] = samples[0][1]["img1.jpg"]
    write_shard(tmp_path / "pairs" / "test-000000.tar", samples)
    with pytest.raises(DatagenError, match=r"test-000000.tar: sample p1: img1.jpg: crc32 [0-9a-f]{8}, its manifest"):
        sift_baseline(tmp_path)


def test_essential_matrix_branch_recovers_rotation_with_translation():
    # Two cameras 1 m apart in the procedural street (datagen.sources.synth): a rotation plus a translation.
    from datagen.sources import synth
    scene = synth.make_scene("street", 0)
    c1 = np.array([0.5, 0.0, 1.6])
    c2 = c1 + np.array([0.6, 0.8, 0.0])
    K = geo.intrinsics(256, 256, 90.0)
    for y1, p1, y2, p2 in [(0.0, 0.0, 15.0, 5.0), (90.0, 5.0, 100.0, -5.0)]:
        a = synth.render_pinhole(scene, c1, geo.camera_to_world(y1, p1), 256, 256, 90.0)
        b = synth.render_pinhole(scene, c2, geo.camera_to_world(y2, p2), 256, 256, 90.0)
        R = geo.relative_rotation(geo.world_to_camera(y1, p1), geo.world_to_camera(y2, p2))
        r = estimate_rotation(a, b, K, translation=True)
        assert r["R"] is not None and r["inliers"] >= 10
        assert geo.rotation_error_deg(r["R"], R) < 2.0
