"""The SIFT baseline: feature matching + RANSAC, evaluated with the model's table.

Per pair: OpenCV SIFT on both images, Lowe's ratio test (0.75), then
  - same panorama (translation_m == 0, a pure rotation): RANSAC on the matched unit rays with
    2-point minimal sets (Kabsch), inliers within `threshold_px` pixels of angle, a Kabsch refit on
    the inliers (twice);
  - different panoramas: cv2.findEssentialMat (RANSAC) and cv2.recoverPose.
Fewer than `min_inliers` (10) inliers, or too few matches to try, counts as a failure. The table
(datagen.training.evaluate.metrics_table) is over the successful pairs only, as for SIFT in Cai et al.;
success and failure counts per overlap class come beside it.
"""
from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pyarrow.compute as pc

from datagen import DatagenError, storage
from datagen import geometry as geo
from datagen.training.evaluate import GROUPS, metrics_table, pair_errors
from datagen.shards.index import crc_problem
from datagen.shards.layout import PAIR_MEMBERS, PAIRS_PARQUET
from datagen.shards.manifest import check_finished, read_table
from datagen.shards.pairs import CRC_COLUMNS, INDEX_COLUMNS, TABLE_COLUMNS, pairs_schema, read_pairs
from datagen.shards.tar import read_shard

RATIO = 0.75
MIN_INLIERS = 10
THRESHOLD_PX = 2.0
ITERATIONS = 1000
DEFAULT_FOV = 90.0


def kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation R minimising sum |b_i - R a_i|^2; a, b (..., N, 3), batched over leading axes."""
    h = np.einsum("...ni,...nj->...ij", a, b)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
    d = np.where(d == 0, 1.0, d)
    fix = np.broadcast_to(np.eye(3), h.shape).copy()
    fix[..., 2, 2] = d
    return np.swapaxes(vt, -1, -2) @ fix @ np.swapaxes(u, -1, -2)


def pixel_rays(pts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit camera rays (N, 3) of index pixel coordinates (N, 2)."""
    h = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ np.linalg.inv(K).T
    return h / np.linalg.norm(h, axis=1, keepdims=True)


def ransac_rotation(r1: np.ndarray, r2: np.ndarray, threshold_rad: float, *, iterations: int = ITERATIONS,
                    seed: int = 0) -> tuple[np.ndarray | None, np.ndarray]:
    """R with r2 ~ R r1 from unit rays (N, 3): 2-point minimal sets, then Kabsch refits on inliers."""
    n = len(r1)
    if n < 2:
        return None, np.zeros(n, bool)
    rng = np.random.default_rng(seed)
    i = rng.integers(0, n, (iterations, 2))
    i = i[i[:, 0] != i[:, 1]]
    if len(i) == 0:
        return None, np.zeros(n, bool)
    cands = kabsch(r1[i], r2[i])                                   # (T, 3, 3)
    cos_t = np.cos(threshold_rad)
    scores = (np.einsum("tij,nj,ni->tn", cands, r1, r2) > cos_t).sum(1)
    R = cands[int(np.argmax(scores))]
    inl = (r1 @ R.T * r2).sum(1) > cos_t
    for _ in range(2):
        if inl.sum() < 2:
            break
        R = kabsch(r1[inl], r2[inl])
        inl = (r1 @ R.T * r2).sum(1) > cos_t
    return R, inl


_SIFT = None


def sift_features(img: np.ndarray):
    global _SIFT
    if _SIFT is None:
        _SIFT = cv2.SIFT_create()
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
    return _SIFT.detectAndCompute(gray, None)


def match(img1: np.ndarray, img2: np.ndarray, ratio: float = RATIO) -> tuple[np.ndarray, np.ndarray]:
    """SIFT matches passing the ratio test: index pixel coordinates (M, 2) in each image."""
    k1, d1 = sift_features(img1)
    k2, d2 = sift_features(img2)
    if d1 is None or d2 is None or len(k1) < 2 or len(k2) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    good = [m for m, n in (p for p in cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2) if len(p) == 2)
            if m.distance < ratio * n.distance]
    p1 = np.array([k1[m.queryIdx].pt for m in good], float).reshape(-1, 2)
    p2 = np.array([k2[m.trainIdx].pt for m in good], float).reshape(-1, 2)
    return p1, p2


def estimate_rotation(img1: np.ndarray, img2: np.ndarray, K: np.ndarray, *, translation: bool = False,
                      ratio: float = RATIO, min_inliers: int = MIN_INLIERS, threshold_px: float = THRESHOLD_PX,
                      seed: int = 0) -> dict:
    """R_rel (camera 1 -> camera 2) of one pair, or R None on failure; with match/inlier counts."""
    p1, p2 = match(img1, img2, ratio)
    out = {"R": None, "matches": len(p1), "inliers": 0}
    if len(p1) < max(5, min_inliers):
        return out
    if not translation:
        R, inl = ransac_rotation(pixel_rays(p1, K), pixel_rays(p2, K), threshold_px / K[0, 0], seed=seed)
        n_inl = int(inl.sum())
    else:
        E, mask = cv2.findEssentialMat(p1, p2, K, method=cv2.RANSAC, prob=0.999, threshold=threshold_px / 2)
        if E is None or E.shape[0] < 3:
            return out
        n_inl, R, _, mask = cv2.recoverPose(E[:3], p1, p2, K, mask=mask)
        n_inl = int(n_inl)
    out["inliers"] = n_inl
    if R is not None and n_inl >= min_inliers:
        out["R"] = np.asarray(R, float)
    return out


# --- over a data folder ---

def _sample_meta(where: str, parts: dict) -> dict:
    """A pair shard sample's JSON, its images checked against the crc32s it records; one line else."""
    try:
        meta = json.loads(parts["json"])
    except (ValueError, RecursionError) as e:
        raise DatagenError(f"{where}: its JSON is not valid ({type(e).__name__})") from None
    if not isinstance(meta, dict):
        raise DatagenError(f"{where}: its JSON is not an object")
    for member, name in zip(("img1.jpg", "img2.jpg"), CRC_COLUMNS):
        problem = crc_problem(parts[member], meta.get(name))
        if problem:
            raise DatagenError(f"{where}: {member}: {problem}")
    return meta


def read_samples(data, split: str = "test"):
    """(json, img1 bytes, img2 bytes) of DATA's `split` pair shards, in manifest order, each image
    checked (its crc32); a finished pair stage only."""
    data = os.fspath(data)
    path = storage.join(data, PAIRS_PARQUET)
    if not storage.exists(path):
        raise DatagenError(f"{path}: no pairs manifest (run `datagen pair` first)")
    doc = check_finished(data, "pair", what="the baseline")
    if "view1_offset" in pairs_schema(data, doc).names:
        yield from _index_pairs(data, path, split, doc)
        return
    t = read_pairs(data, columns=["split", "shard"], doc=doc).to_pydict()
    shards = sorted({s for s, sp in zip(t["shard"], t["split"]) if sp == split})
    if not shards:
        raise DatagenError(f"{path}: no {split} pairs")
    for rel in shards:
        sp = storage.join(data, storage.check_relpath(rel, "shard", path))
        for key, p in read_shard(sp):
            if not set(PAIR_MEMBERS) <= set(p):
                raise DatagenError(f"{sp}: sample {key} lacks {', '.join(m for m in PAIR_MEMBERS if m not in p)}")
            yield _sample_meta(f"{sp}: sample {key}", p), p["img1.jpg"], p["img2.jpg"]


def _index_pairs(data: str, path: str, split: str, doc: dict, chunk: int = 256):
    """The same, for an index-store folder: each sample built from its row, JPEGs read by offset."""
    from datagen.shards.index import ViewReader, pair_samples
    have = set(pairs_schema(data, doc).names)  # no camera columns: paired before them
    t = read_pairs(data, columns=[c for c in (*TABLE_COLUMNS, *INDEX_COLUMNS) if c in have], doc=doc)
    t = t.filter(pc.equal(t.column("split"), split)).sort_by([("shard", "ascending"), ("index", "ascending")])
    if not t.num_rows:
        raise DatagenError(f"{path}: no {split} pairs")
    records = (doc.get("pair") or {}).get("view_shards") or (doc.get("render") or {}).get("shards", [])
    with ViewReader(data, {r["path"]: int(r["size"]) for r in records}) as reader:
        for a in range(0, t.num_rows, chunk):
            for s in pair_samples(t.slice(a, chunk).to_pydict(), reader):
                if s.bad or s.lost:
                    raise DatagenError(f"{path}: pair {s.key} ({s.where}): {s.bad or s.lost[1]}")
                yield json.loads(s.parts["json"]), s.parts["img1.jpg"], s.parts["img2.jpg"]


def _view_fov(data) -> dict[str, float]:
    path = storage.join(os.fspath(data), "views.parquet")
    if not storage.exists(path):
        return {}
    t = read_table(path, kind="views", columns=["view_id", "fov_deg"], required=["view_id", "fov_deg"]).to_pydict()
    return dict(zip(t["view_id"], t["fov_deg"]))


def _decode(b: bytes, where: str) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise DatagenError(f"{where}: undecodable JPEG")
    return img


def sift_baseline(data, *, split: str = "test", limit: int | None = None, ratio: float = RATIO,
                  min_inliers: int = MIN_INLIERS, threshold_px: float = THRESHOLD_PX, seed: int = 0,
                  json_path=None, progress: bool = False, per_pair: dict | None = None) -> dict:
    """`datagen baseline sift DATA`: the SIFT baseline over DATA's test pairs; returns the table with
    `counts` {class: {success, failure}} and writes it as JSON to json_path when given. `per_pair`,
    a dict, receives evaluate.pair_errors of the successful pairs (and their pair_id)."""
    fovs = _view_fov(data)
    pred, true, ov, pa, ta, ids = [], [], [], [], [], []
    counts = {g: {"success": 0, "failure": 0} for g in GROUPS}
    n = 0
    for meta, b1, b2 in read_samples(data, split):
        if limit is not None and n >= limit:
            break
        n += 1
        where = f"{data}: pair {meta.get('pair_id')}"
        img1, img2 = _decode(b1, where), _decode(b2, where)
        h, w = img1.shape[:2]
        K = geo.intrinsics(w, h, float(fovs.get(meta.get("view1"), DEFAULT_FOV)))
        r = estimate_rotation(img1, img2, K, translation=float(meta["translation_m"]) > 0, ratio=ratio,
                              min_inliers=min_inliers, threshold_px=threshold_px, seed=seed + n)
        cls = meta["overlap"]
        ok = r["R"] is not None
        counts[cls]["success" if ok else "failure"] += 1
        counts["all"]["success" if ok else "failure"] += 1
        if ok:
            pred.append(r["R"])
            true.append(np.asarray(meta["rotation"], float).reshape(3, 3))
            ov.append(cls)
            ids.append(meta.get("pair_id"))
            y, p1, p2 = _angles_of(r["R"])
            pa.append((y, p1, p2))
            ta.append((meta["rel_yaw_deg"], meta["pitch1_deg"], meta["pitch2_deg"]))
    if n == 0:
        raise DatagenError(f"{data}: no {split} pairs to evaluate")
    if pred:
        table = metrics_table(np.array(pred), np.array(true), np.array(ov), pred_angles=np.array(pa),
                              true_angles=np.array(ta))
    else:
        table = {"n": 0, "rotation": {g: {"n": 0, "mean": None, "median": None, "within_10": None} for g in GROUPS}}
    table["counts"] = counts
    table["pairs"] = n
    if per_pair is not None:
        per_pair.update(pair_errors(np.array(pred).reshape(-1, 3, 3), np.array(true).reshape(-1, 3, 3)),
                        pair_id=ids)
    if json_path:
        storage.write_text(json_path, json.dumps(table, indent=2) + "\n")
    return table


def _angles_of(R: np.ndarray) -> tuple[float, float, float]:
    """(rel_yaw, pitch1, pitch2) of R = Rx(-p2) Ry(-yaw) Rx(p1) (geometry.rotation_from_labels).

    That is the proper X-Y-X Euler decomposition Rx(a) Ry(b) Rx(c); of its two solutions the one
    with pitches within +-90 deg is taken. Exact for zero-roll pairs; a general R gets that reading.
    """
    b = np.arccos(np.clip(R[0, 0], -1.0, 1.0))
    if np.sin(b) < 1e-9:  # gimbal: only a + c is defined; give it to pitch 1
        sols = [(0.0, b, np.arctan2(R[2, 1], R[1, 1]))]
    else:
        sols = [(np.arctan2(R[1, 0], -R[2, 0]), b, np.arctan2(R[0, 1], R[0, 2])),
                (np.arctan2(-R[1, 0], R[2, 0]), -b, np.arctan2(-R[0, 1], -R[0, 2]))]
    a, b, c = min((np.rad2deg(s) for s in sols), key=lambda s: max(abs(s[0]), abs(s[2])))
    return float(geo.wrap_deg(-b)), float(c), float(-a)
