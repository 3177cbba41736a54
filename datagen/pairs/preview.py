"""`datagen preview`: a PNG of a few pairs, both crops beside their panorama(s) with footprints.

A crop's footprint is its border pixels sent through the camera (geometry.intrinsics), rotated
into the panorama frame (geometry.camera_to_panorama) and mapped to equirectangular pixels.
The crops are read by offset and checked (shards.index.ViewReader: a whole JPEG, its crc32), and
a panorama whose file changed since render (its sha256 in panoramas.parquet) is refused: the
footprints would be drawn on another picture.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from datagen import DatagenError
from datagen.runtime import seeding
from datagen import geometry as geo
from datagen.shards import manifest
from datagen.shards.index import ViewReader
from datagen.shards.layout import PAIRS_PARQUET, PANORAMAS_KIND, PANORAMAS_PARQUET
from datagen.shards.manifest import read_views
from datagen.shards.pairs import CRC_COLUMNS, read_pairs
from datagen.sources.panorama import content_sha256, read_file
from datagen.storage import atomic_write, local_folder

COLOURS = ((0, 200, 255), (255, 80, 200))  # BGR: view 1 amber, view 2 magenta
ROW_H = 256


def crop_border(width: int, height: int, per_edge: int = 48) -> np.ndarray:
    """Index pixel coordinates (N, 2) around the crop's outer border, in order."""
    t = np.linspace(0.0, 1.0, per_edge, endpoint=False)
    x0, x1, y0, y1 = -0.5, width - 0.5, -0.5, height - 0.5
    top = np.c_[x0 + t * (x1 - x0), np.full_like(t, y0)]
    right = np.c_[np.full_like(t, x1), y0 + t * (y1 - y0)]
    bottom = np.c_[x1 - t * (x1 - x0), np.full_like(t, y1)]
    left = np.c_[np.full_like(t, x0), y1 - t * (y1 - y0)]
    return np.vstack([top, right, bottom, left])


def footprint(view: dict, pano_w: int, pano_h: int, per_edge: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Panorama index coordinates (u, v) of a view's border."""
    w, h, fov = int(view["width"]), int(view["height"]), float(view["fov_deg"])
    uv = crop_border(w, h, per_edge)
    rays = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(geo.intrinsics(w, h, fov)).T
    r = geo.camera_to_panorama(view["yaw_deg"], view["pitch_deg"], view["roll_deg"], view["heading_deg"],
                               view.get("pano_pitch_deg", 0.0), view.get("pano_roll_deg", 0.0))
    lon, lat = geo.direction_to_lonlat(rays @ r.T)
    return geo.lonlat_to_pixel(lon, lat, pano_w, pano_h)


def draw_footprint(img: np.ndarray, u: np.ndarray, v: np.ndarray, colour, thickness: int = 2) -> None:
    """Closed outline; segments that cross the +-180 seam are split at the image edge."""
    w = img.shape[1]
    n = len(u)
    for i in range(n):
        a, b = (u[i], v[i]), (u[(i + 1) % n], v[(i + 1) % n])
        if abs(b[0] - a[0]) > w / 2:  # wraps: draw two halves to the edges
            shift = w if b[0] < a[0] else -w
            pieces = [(a, (b[0] + shift, b[1])), ((a[0] - shift, a[1]), b)]
        else:
            pieces = [(a, b)]
        for p, q in pieces:
            cv2.line(img, (int(round(p[0])), int(round(p[1]))), (int(round(q[0])), int(round(q[1]))),
                     colour, thickness, cv2.LINE_AA)


def panorama_paths(data_dir: Path) -> dict[str, tuple[str, str | None]]:
    """pano_id -> (image path, sha256 at render or None), from DIR/panoramas.parquet, else the
    catalog recorded in dataset.json (no sha256 there)."""
    table = data_dir / PANORAMAS_PARQUET
    if table.exists():
        t = manifest.read_table(table, kind=PANORAMAS_KIND, required=["pano_id", "path", "sha256"]).to_pydict()
        return {pid: (path, sha) for pid, path, sha in zip(t["pano_id"], t["path"], t["sha256"])}
    render = manifest.read_dataset(data_dir).get("render") or {}
    src = (render.get("catalog") or {}).get("path")
    if not src:
        raise DatagenError(f"{manifest.dataset_path(data_dir)}: no catalog recorded (run `datagen render`)")
    from datagen.sources.catalog import load_catalog
    kind = (render.get("catalog") or {}).get("kind")
    cat = load_catalog(None if kind == "embedded" else src)
    return {p.pano_id: (p.path, None) for p in cat.panoramas}


def _fit(img: np.ndarray, h: int) -> np.ndarray:
    return cv2.resize(img, (max(1, int(round(img.shape[1] * h / img.shape[0]))), h), interpolation=cv2.INTER_AREA)


def _label(img: np.ndarray, text: str, y: int = 16) -> None:
    cv2.putText(img, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)


def choose_pairs(pairs: dict, n: int, seed: int) -> list[int]:
    """n pairs, deterministic from seed: same- and cross-panorama ones in turn (a same one first)
    while both last, then whichever kind is left."""
    k = len(pairs["pair_id"])
    perm = seeding.generator(seed, seeding.tag_key("preview")).permutation(k)
    cross = [i for i in perm if pairs["pano1"][i] != pairs["pano2"][i]]
    same = [i for i in perm if pairs["pano1"][i] == pairs["pano2"][i]]
    out = []
    while len(out) < min(n, k):
        for pool in (same, cross):
            if pool and len(out) < n:
                out.append(pool.pop(0))
    return out


def preview_pairs(data_dir, out, *, n: int = 4, seed: int = 0, pair_ids: list[str] | None = None) -> str:
    """Write a PNG with one row per pair: crop 1, crop 2, panorama(s) with both footprints."""
    seed = seeding.check_seed(seed)
    data_dir, out = local_folder(data_dir, "DIR", "preview"), local_folder(out, "--out", "preview")
    if n < 1:
        raise DatagenError(f"--n must be >= 1 (got {n})")
    path = data_dir / PAIRS_PARQUET
    if not path.exists():
        raise DatagenError(f"{path}: does not exist (run `datagen pair` first)")
    doc = manifest.check_finished(data_dir, "pair", what="preview")
    pairs = read_pairs(data_dir, required=CRC_COLUMNS, doc=doc).to_pydict()
    if not pairs["pair_id"]:
        raise DatagenError(f"{path}: holds no pairs")
    if pair_ids:
        where = {p: i for i, p in enumerate(pairs["pair_id"])}
        missing = [p for p in pair_ids if p not in where]
        if missing:
            raise DatagenError(f"{path}: no pair {missing[0]!r}")
        chosen = [where[p] for p in pair_ids]
    else:
        chosen = choose_pairs(pairs, n, seed)
    views = read_views(data_dir)
    row_of = {v: i for i, v in enumerate(views["view_id"])}
    paths = panorama_paths(data_dir)
    panos: dict[str, np.ndarray] = {}

    def pano(pid):
        if pid not in panos:
            if pid not in paths:
                raise DatagenError(f"{data_dir}: no panorama file recorded for {pid!r}")
            file, sha = paths[pid]
            data = read_file(file)
            if sha is not None and content_sha256(data) != sha:
                raise DatagenError(f"{file}: panorama {pid!r} changed since render (its sha256 differs from "
                                   f"{data_dir / PANORAMAS_PARQUET}'s): the crops would be drawn on another "
                                   "picture; rerun datagen render")
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                raise DatagenError(f"{file}: cannot read panorama image")
            panos[pid] = cv2.resize(img, (2 * ROW_H, ROW_H), interpolation=cv2.INTER_AREA)
        return panos[pid].copy()

    sizes = {r["path"]: int(r["size"]) for r in (doc.get("render") or {}).get("shards", [])} or None
    rows = []
    for k in chosen:
        vrows = []
        for j in (1, 2):
            vid = pairs[f"view{j}"][k]
            if vid not in row_of:
                raise DatagenError(f"{path}: view {vid!r} is not in views.parquet (re-run `datagen pair`)")
            vrows.append({c: views[c][row_of[vid]] for c in views})
            if int(vrows[-1]["crc32"]) != pairs[f"view{j}_crc32"][k]:
                raise DatagenError(f"{path}: view {vid!r} is not the one views.parquet holds (crc32 differs): "
                                   "the views changed since pairing; rerun `datagen pair`")
        crops = []
        for j, v in enumerate(vrows):
            ref = (str(v["shard"]), int(v["offset"]), int(v["size"]), int(v["crc32"]))
            with ViewReader(data_dir, sizes) as reader:
                data, bad, lost = reader.read([ref])[0]
            if bad or lost:
                raise DatagenError(f"{data_dir / ref[0]}: view {v['view_id']} at offset {ref[1]}: {bad or lost}")
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                raise DatagenError(f"{data_dir / v['shard']}: view {v['view_id']} is not a readable JPEG")
            img = _fit(img, ROW_H)
            cv2.rectangle(img, (0, 0), (img.shape[1] - 1, img.shape[0] - 1), COLOURS[j], 4)
            _label(img, f"{j + 1}: yaw {v['world_yaw_deg']:.0f} pitch {v['pitch_deg']:.0f}")
            crops.append(img)
        p1, p2 = pairs["pano1"][k], pairs["pano2"][k]
        pano_imgs = [pano(p1)] if p1 == p2 else [pano(p1), pano(p2)]
        for j, v in enumerate(vrows):
            target = pano_imgs[0] if p1 == p2 else pano_imgs[j]
            u, vv = footprint(v, target.shape[1], target.shape[0])
            draw_footprint(target, u, vv, COLOURS[j])
        for j, img in enumerate(pano_imgs):
            _label(img, p1 if p1 == p2 else (p1, p2)[j])
        if len(pano_imgs) == 1:
            pano_imgs.append(np.full_like(pano_imgs[0], 40))
        row = np.hstack(crops + pano_imgs)
        _label(row, f"{pairs['pair_id'][k]}  angle {pairs['angle_deg'][k]:.1f} deg  {pairs['overlap'][k]}  "
                    f"rel yaw {pairs['rel_yaw_deg'][k]:.1f}  t {pairs['translation_m'][k]:.2f} m",
               y=ROW_H - 8)
        rows.append(row)
    sheet = np.vstack(rows)
    ok, buf = cv2.imencode(".png", sheet)
    if not ok:
        raise DatagenError(f"{out}: PNG encoding failed")
    with atomic_write(out) as f:
        f.write(buf.tobytes())
    return str(out)
