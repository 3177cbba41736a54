"""Each view's camera, end to end: render with per-view distributions (fov, roll, aspect with portraits)
and a radial lens, pair (shards store and index store), then read it back.

(a) every pair row's camera columns and every sample JSON's camera keys are views.parquet's for its
    views (view1 -> ...1, view2 -> ...2), with the types the loader reads;
(b) PairLoader(resize="letterbox", intrinsics=True, fields=("up", "latitude")) on the paired dataset
    gives K1/K2 equal to a letterbox computed here from views.parquet's fx, fy, cx, cy (no datagen
    code: scale to the long side, offsets floor((S - n)/2), OpenCV's index convention), and latitude
    fields finite inside the mask, equal (pinhole) to asin(ray . up) computed here from K and
    views.parquet's gravity;
(c) pairs written without camera columns (a dataset paired before them) still load, and asked for
    intrinsics stop with one line.

fx1 taken from view 2 or a negated gravity fail (a) and (b) (bench/mutants.py pair-camera-gravity-sign).
"""
from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import sample_dir
from datagen import DatagenError
from datagen.loader import PairLoader
from datagen.pairs import pair_dataset
from datagen.shards import manifest
from datagen.shards.pairs import CAMERA_COLUMNS, TABLE_COLUMNS
from datagen.shards.tar import read_shard
from datagen.views.render import render_dataset

S = 40  # the loader's square
CAMERAS = dict(fov="uniform:55:100", fov_axis="long", roll="uniform:-60:60", aspect="choice:4/3,2", portrait=0.5,
               pitch="uniform:-30:30")
LENSES = {"pinhole": {}, "radial": dict(lens="radial", lens_params=["k1=uniform:-0.06:0.06"])}
# views.parquet column of each camera key (written here, not imported: an oracle of the names)
VIEW_OF = {"camera{k}_model": "camera_model", "fx{k}": "fx", "fy{k}": "fy", "cx{k}": "cx", "cy{k}": "cy",
           "camera{k}_params": "camera_params", "width{k}": "width", "height{k}": "height",
           "roll{k}_deg": "roll_deg", "gravity{k}": "gravity"}


@pytest.fixture(scope="module", params=[(lens, store) for lens in LENSES for store in ("shards", "index")],
                ids=lambda p: "-".join(p))
def paired(request, tmp_path_factory):
    lens, store = request.param
    root = tmp_path_factory.mktemp(f"cams-{lens}-{store}")
    d = root / "d"
    render_dataset(sample_dir(), d, views_per_pano=6, size=48, workers=1, progress=False, seed=5,
                   **CAMERAS, **LENSES[lens])
    pair_dataset(d, pairs_per_pano=6, test_pairs=4, shard_size=5, workers=1, progress=False, store=store)
    views = {r["view_id"]: r for r in manifest.read_table(d / "views.parquet", kind="views").to_pylist()}
    return lens, store, d, views


def test_the_render_has_what_the_test_needs(paired):
    lens, _, _, views = paired
    shapes = {(v["width"], v["height"]) for v in views.values()}
    assert any(w > h for w, h in shapes) and any(w < h for w, h in shapes)  # landscape and portrait
    assert len({round(v["fx"], 6) for v in views.values()}) > 3 and any(abs(v["roll_deg"]) > 5 for v in views.values())
    assert {v["camera_model"] for v in views.values()} == {lens}


def test_pair_rows_and_sample_jsons_carry_their_views_cameras(paired):
    _, store, d, views = paired
    rows = pq.read_table(d / "pairs.parquet").to_pylist()
    assert rows and tuple(pq.read_schema(d / "pairs.parquet" / "part-00000.parquet").names[:len(TABLE_COLUMNS)]) == TABLE_COLUMNS
    for r in rows:
        for k in (1, 2):
            v = views[r[f"view{k}"]]
            for key, col in VIEW_OF.items():
                assert r[key.format(k=k)] == v[col], (r["pair_id"], key.format(k=k))
    if store == "shards":  # the JSON of each sample in the tars; the index store's is made by the loader (below)
        metas = [json.loads(p["json"]) for t in sorted((d / "pairs").glob("*.tar")) for _, p in read_shard(t)]
        assert len(metas) == len(rows)
        by_id = {r["pair_id"]: r for r in rows}
        for m in metas:
            assert {c: m[c] for c in CAMERA_COLUMNS} == {c: by_id[m["pair_id"]][c] for c in CAMERA_COLUMNS}
            for k in (1, 2):
                assert type(m[f"camera{k}_model"]) is str and type(m[f"width{k}"]) is int
                assert type(m[f"height{k}"]) is int and all(type(x) is float for x in m[f"camera{k}_params"])
                assert len(m[f"gravity{k}"]) == 3 and all(type(x) is float for x in m[f"gravity{k}"])


def letterbox_K(v: dict, size: int) -> np.ndarray:
    """The letterboxed camera's K from a views.parquet row, by hand: pixel edges scale (a centre at
    index u is at u + 1/2 in edge coordinates), then the image is moved to floor((S - n)/2)."""
    w, h = v["width"], v["height"]
    s = size / max(w, h)
    nw, nh = (size, max(1, round(h * s))) if w >= h else (max(1, round(w * s)), size)
    ox, oy = (size - nw) // 2, (size - nh) // 2
    sx, sy = nw / w, nh / h
    return np.array([[v["fx"] * sx, 0.0, (v["cx"] + 0.5) * sx - 0.5 + ox],
                     [0.0, v["fy"] * sy, (v["cy"] + 0.5) * sy - 0.5 + oy],
                     [0.0, 0.0, 1.0]])


def pinhole_latitude(K: np.ndarray, gravity, size: int) -> np.ndarray:
    """asin(ray . up) of every pixel centre of a pinhole K: up is minus the gravity."""
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    return np.arcsin(np.clip(rays @ -np.asarray(gravity, np.float64), -1.0, 1.0))


def test_loader_intrinsics_and_fields_from_the_paired_dataset(paired):
    lens, _, d, views = paired
    loader = PairLoader(d, split="train", batch_size=4, image_size=S, shuffle=False, num_workers=0, resize="letterbox",
                        intrinsics=True, fields=("up", "latitude"))
    seen, worst_k, worst_lat = 0, 0.0, 0.0
    for b in loader:
        for j, pid in enumerate(b["pair_id"]):
            row = next(r for r in pq.read_table(d / "pairs.parquet", filters=[("pair_id", "=", pid)]).to_pylist())
            for k in (1, 2):
                v = views[row[f"view{k}"]]
                want = letterbox_K(v, S)
                got = b[f"K{k}"][j].numpy().astype(np.float64)
                worst_k = max(worst_k, float(np.abs(got - want).max()))
                mask = b[f"mask{k}"][j].numpy()
                lat = b[f"latitude{k}"][j].numpy().astype(np.float64)
                up = b[f"up{k}"][j].numpy()
                assert mask.any() and np.isfinite(lat[mask]).all() and np.isfinite(up[mask]).all()
                assert np.isnan(lat[~mask]).all()
                if lens == "pinhole":
                    worst_lat = max(worst_lat, float(np.abs(lat[mask] - pinhole_latitude(want, v["gravity"], S)[mask]).max()))
                else:  # at the pixel nearest the principal point the ray is within a pixel of the axis
                    cy, cx = int(round(want[1, 2])), int(round(want[0, 2]))
                    axis = math.asin(-v["gravity"][2])
                    assert abs(lat[cy, cx] - axis) < 1.5 / want[0, 0] + 1e-3, (pid, k)
            seen += 1
    assert seen == len(pq.read_table(d / "pairs.parquet", filters=[("split", "=", "train")]))
    # float32 K (values under 64 px) against float64: measured 1.9e-6 px (half a float32 ulp), both lenses
    assert worst_k <= 5e-6
    # float32 latitudes against float64: measured 6.0e-8 rad (pinhole); bound 1.5e-7
    assert worst_lat <= 1.5e-7


def test_pairs_without_cameras_still_load_and_asked_for_intrinsics_say_one_line(paired, tmp_path):
    _, store, d, _ = paired
    old = tmp_path / "old"
    shutil.copytree(d, old)
    for part in sorted((old / "pairs.parquet").glob("part-*.parquet")):
        t = pq.read_table(part)
        pq.write_table(t.drop_columns(list(CAMERA_COLUMNS)).replace_schema_metadata(t.schema.metadata), part,
                       compression="zstd")
    if store == "shards":  # the samples as before the cameras: their JSON without the keys
        from datagen.shards.tar import write_shard
        for tar in sorted((old / "pairs").glob("*.tar")):
            samples = []
            for key, p in read_shard(tar):
                m = {c: x for c, x in json.loads(p["json"]).items() if c not in CAMERA_COLUMNS}
                samples.append((key, {**p, "json": json.dumps(m).encode()}))
            write_shard(tar, samples)
    doc = json.loads((old / "dataset.json").read_text())
    doc["pair"].pop("pairs_parquet", None)  # the parts changed: read the folder as it is
    (old / "dataset.json").write_text(json.dumps(doc))
    kw = dict(split="train", batch_size=4, image_size=S, shuffle=False, num_workers=0)
    assert sum(len(b["pair_id"]) for b in PairLoader(old, resize="letterbox", **kw)) > 0
    with pytest.raises(DatagenError, match=r"carry no camera .*re-pair") as e:
        list(PairLoader(old, intrinsics=True, **kw))
    assert "\n" not in str(e.value)
