"""Labels against the images: SIFT matches between the two crops of large-overlap pairs.

Rays through matched keypoints of crop 1 and crop 2 are related by the pair's rotation
(x2 = R_rel x1, same panorama so no translation); a rotation fitted to them with Kabsch inside
RANSAC must agree with the `rotation` label.
"""
from __future__ import annotations

import json

import cv2
import numpy as np
import pyarrow.parquet as pq

from datagen import geometry as geo
from datagen.pairs.stage import pair_dataset
from datagen.shards.tar import read_shard

from pair_support import PANOS, make_views_dir

SIZE, FOV = 256, 90.0


def kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """R minimising sum |b_i - R a_i|^2 (unit rays)."""
    u, _, vt = np.linalg.svd(b.T @ a)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def fit_rotation(r1: np.ndarray, r2: np.ndarray, rng, iters=300, thresh_deg=0.3):
    best = None
    cos_t = np.cos(np.deg2rad(thresh_deg))
    for _ in range(iters):
        idx = rng.choice(len(r1), 3, replace=False)
        R = kabsch(r1[idx], r2[idx])
        inl = np.einsum("ij,ij->i", r1 @ R.T, r2) > cos_t
        if best is None or inl.sum() > best.sum():
            best = inl
    return kabsch(r1[best], r2[best]), int(best.sum())


def rays(pts: np.ndarray) -> np.ndarray:
    k_inv = np.linalg.inv(geo.intrinsics(SIZE, SIZE, FOV))
    r = np.c_[pts, np.ones(len(pts))] @ k_inv.T
    return r / np.linalg.norm(r, axis=1, keepdims=True)


def test_sift_rotation_agrees_with_labels(tmp_path):
    names = ["interior.jpg", "courtyard.jpg", "city.jpg"]
    rows = [{"pano_id": n.split(".")[0], "path": str(PANOS / n), "heading_deg": 25.0 * i}
            for i, n in enumerate(names)]
    d = make_views_dir(tmp_path, rows, views_per_pano=14, size=SIZE, render=True, pitch_max=25)
    pair_dataset(d, pairs_per_pano=12, overlap_mix="large=1,small=0,none=0", test_pairs=0,
                 shard_size=100, workers=1, progress=False)
    recs = {r["pair_id"]: r for r in pq.read_table(d / "pairs.parquet").to_pylist()}
    assert recs and all(r["overlap"] == "large" for r in recs.values())
    sift = cv2.SIFT_create()
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    rng = np.random.default_rng(0)
    errors = []
    for shard in sorted((d / "pairs").iterdir()):
        for key, parts in read_shard(shard):
            label = np.reshape(recs[key]["rotation"], (3, 3))
            assert json.loads(parts["json"])["pair_id"] == key
            g = [cv2.imdecode(np.frombuffer(parts[f"img{j}.jpg"], np.uint8), cv2.IMREAD_GRAYSCALE) for j in (1, 2)]
            (k1, d1), (k2, d2) = (sift.detectAndCompute(x, None) for x in g)
            if d1 is None or d2 is None or len(k1) < 8 or len(k2) < 8:
                continue
            good = [m for m, n in matcher.knnMatch(d1, d2, k=2) if m.distance < 0.75 * n.distance]
            if len(good) < 15:
                continue
            p1 = np.float64([k1[m.queryIdx].pt for m in good])  # OpenCV keypoints: index coordinates
            p2 = np.float64([k2[m.trainIdx].pt for m in good])
            R, n_in = fit_rotation(rays(p1), rays(p2), rng)
            if n_in < 12:
                continue
            errors.append(float(geo.rotation_error_deg(R, label)))
            # a wrong convention (e.g. the transpose) would not fit
            assert geo.rotation_error_deg(R, label.T) > 2 * errors[-1] or recs[key]["angle_deg"] < 3
    assert len(errors) >= 10, f"only {len(errors)} pairs had enough SIFT matches"
    assert np.median(errors) < 1.0, f"median rotation error {np.median(errors):.2f} deg"
    assert np.percentile(errors, 80) < 2.0
