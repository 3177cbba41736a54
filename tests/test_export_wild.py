"""`datagen export extremerotation-wild` and `datagen export calibration`.

The wild export is read back by a reimplementation, written here from TAU-VAILab/ExtremeRotationsInTheWild
(commit 526062714f55ce55f82c142f76a94e3f047a469a) ExtremeRotationInTheWild/datasets/pairwise_dataloader.py
(RotationDataset, data_type "panorama", stages 90_fov and d_fov, get_angle) and
trainers/utils/compute_utils.py (compute_rotation_matrix_from_viewpoint, compute_gt_rmat); it shares
no code with datagen. Overlap fractions are checked against Monte-Carlo rays.
"""
from __future__ import annotations

import csv
import math
import os
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from conftest import sample_panorama_files
from datagen import DatagenError
from datagen.cli import app
from datagen.pairs.stage import pair_dataset
from datagen.views.render import render_dataset

# reference camera axes -> OpenCV's (their x right... as the reference code's frame; a literal here)
P = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
MC_RAYS = 200_000


def _make(root, seed=0, **render):
    d = root / "data"
    render_dataset(None, d, views_per_pano=8, size=32, workers=1, progress=False, seed=seed, **render)
    pair_dataset(d, pairs_per_pano=8, cross_pairs_per_pano=2, test_pairs=6, shard_size=20, workers=1,
                 progress=False, seed=seed)
    return d


@pytest.fixture(scope="module")
def wild(tmp_path_factory):
    return _make(tmp_path_factory.mktemp("wild"), fov="uniform:45:90")


# --- the in-the-wild reader, as its code reads --------------------------------------------------

def _viewpoint_matrix(x, y):
    """compute_rotation_matrix_from_viewpoint: rotax = x, rotay = -y, in float32 (its FloatTensor)."""
    x, y = np.float32(x), np.float32(-y)
    c1, s1, c2, s2 = np.cos(x), np.sin(x), np.cos(y), np.sin(y)
    return np.array([[c2, s1 * s2, c1 * s2], [0, c1, -s1], [-s2, s1 * c2, c1 * c2]], np.float32)


def wild_reader(root, pairs_file, stage):
    """RotationDataset(root, pairs_file=..., data_type="panorama", stage_type=stage): every item."""
    import cv2
    pairs = np.load(pairs_file, allow_pickle=True).item()  # __init__
    items = []
    for index in range(len(pairs)):  # __len__ is len(self.pairs); __getitem__ indexes self.pairs[index]
        img1, img2 = pairs[index]["img1"], pairs[index]["img2"]
        item = {"overlap_amount": pairs[index]["overlap_amount"]}
        for n, img in (("1", img1), ("2", img2)):
            path = os.path.join(root, img["path"])
            item[f"rotation_x{n}"], item[f"rotation_y{n}"] = img["x"], img["y"]
            item[f"fov{n}"] = np.rad2deg(img["fov"])
            image = cv2.imread(path, cv2.IMREAD_COLOR)  # imread_cv2 (d_fov) / PIL open (90_fov)
            assert image is not None, path
            if stage == "d_fov":  # get_cropped_image_w_ar: W, H, C = image.shape; pads into (H, W, C)
                W, H, _ = image.shape
                assert W == H, "its pad_image[...] = crop holds only for square images"
            item[f"path{n}" if n == "2" else "path"] = path
        # get_angle / compute_gt_rmat: M2 M1^T
        item["gt"] = _viewpoint_matrix(img2["x"], img2["y"]) @ _viewpoint_matrix(img1["x"], img1["y"]).T
        items.append(item)
    return items


def _mc_overlap(v1, v2, r_rel, rng):
    """Share of image 1's area whose rays land inside image 2: uniform points of image 1, in float64."""
    u = rng.uniform(-0.5, v1["width"] - 0.5, MC_RAYS)
    v = rng.uniform(-0.5, v1["height"] - 0.5, MC_RAYS)
    d = np.stack([(u - v1["cx"]) / v1["fx"], (v - v1["cy"]) / v1["fy"], np.ones_like(u)])
    x, y, z = r_rel @ d
    with np.errstate(divide="ignore", invalid="ignore"):
        u2, v2_ = v2["fx"] * x / z + v2["cx"], v2["fy"] * y / z + v2["cy"]
    inside = (z > 0) & (u2 >= -0.5) & (u2 < v2["width"] - 0.5) & (v2_ >= -0.5) & (v2_ < v2["height"] - 0.5)
    return inside.mean()


def _view_bytes(d, v):
    with open(d / v["shard"], "rb") as f:
        f.seek(v["offset"])
        return f.read(v["size"])


def test_wild_export_reads_back_through_its_loader(wild, tmp_path):
    dest = tmp_path / "out"
    res = CliRunner().invoke(app, ["export", "extremerotation-wild", str(wild), "--dest", str(dest)])
    assert res.exit_code == 0, res.output
    pairs = pq.read_table(wild / "pairs.parquet").to_pylist()
    views = {v["view_id"]: v for v in pq.read_table(wild / "views.parquet").to_pylist()}
    assert len({round(v["vfov_deg"], 3) for v in views.values()}) > 10  # a per-view fov, not one value
    rng = np.random.default_rng(7)
    rot_err, fov_err, z_max, n = 0.0, 0.0, 0.0, 0
    classes = set()
    for split in ("train", "test"):
        ours = sorted((r for r in pairs if r["split"] == split), key=lambda r: (r["shard"], r["index"]))
        assert ours
        for stage in ("90_fov", "d_fov"):
            items = wild_reader(str(dest), dest / f"{split}_pair_rotation.npy", stage)
            assert len(items) == len(ours)
        raw = np.load(dest / f"{split}_pair_rotation.npy", allow_pickle=True).item()
        for it, r, i in zip(items, ours, range(len(ours))):
            assert it["path"] == os.path.join(str(dest), r["pano1"], r["view1"] + ".jpg")
            assert it["path2"] == os.path.join(str(dest), r["pano2"], r["view2"] + ".jpg")
            want = np.reshape(r["rotation"], (3, 3))
            rot_err = max(rot_err, np.abs(P @ it["gt"].astype(np.float64) @ P.T - want).max())
            for k, vid in (("1", r["view1"]), ("2", r["view2"])):
                v = views[vid]
                assert v["roll_deg"] == 0.0
                indep = math.degrees(2 * math.atan(v["height"] / 2 / v["fy"]))  # pinhole, from fy and height
                fov_err = max(fov_err, abs(it[f"fov{k}"] - v["vfov_deg"]), abs(it[f"fov{k}"] - indep))
                assert (dest / v["pano_id"] / f"{vid}.jpg").read_bytes() == _view_bytes(wild, v)
            # the evaluation's masks: np.asarray(overlap_amount_array) == "none" / "large" / "small"
            assert it["overlap_amount"] == r["overlap"] and isinstance(it["overlap_amount"], str)
            classes.add(it["overlap_amount"])
            v1, v2 = views[r["view1"]], views[r["view2"]]
            for got, a, b, rr in ((raw[i]["overlap_fraction_12"], v1, v2, want),
                                  (raw[i]["overlap_fraction_21"], v2, v1, want.T)):
                p = _mc_overlap(a, b, rr, rng)
                sigma = math.sqrt(max(p * (1 - p), 1 / MC_RAYS) / MC_RAYS)
                z_max = max(z_max, abs(got - p) / sigma)
                n += 1
    print(f"pairs x directions {n}: rotation max err {rot_err:.2e}, fov max err {fov_err:.2e} deg, "
          f"overlap vs Monte-Carlo max {z_max:.2f} sigma")
    assert classes == {"large", "small", "none"}
    assert rot_err < 6e-7  # float32 matrices, as its FloatTensor: measured 2.1e-7
    assert fov_err < 5e-14  # float64 round-off: measured 1.4e-14 deg
    assert z_max < 4.5  # 44 estimates, each ~N(0, 1) in sigma units if ours is exact: measured max 2.09


def test_wild_export_refuses_what_its_format_cannot_say(tmp_path):
    from datagen.shards.export import export_extremerotation_wild
    cases = [(dict(roll="uniform:-20:20"), r"has roll -?[0-9.]+°"),
             (dict(lens="radial", lens_params=["k1=uniform:-0.1:0.1"]), "is a radial camera"),
             (dict(aspect="choice:4/3"), r"is 32x24 \(its d_fov crop reads square images only\)")]
    for k, (kw, what) in enumerate(cases):
        d = _make(tmp_path / f"c{k}", **kw)
        with pytest.raises(DatagenError, match=what + r".*the extremerotation-wild \(TAU-VAILab"):
            export_extremerotation_wild(d, tmp_path / f"o{k}")
        assert not (tmp_path / f"o{k}").exists()  # nothing written
    res = CliRunner().invoke(app, ["export", "extremerotation-wild", str(d), "--dest", str(tmp_path / "o")])
    assert res.exit_code == 2 and res.output.startswith("error: ") and res.output.count("\n") == 1, res.output


def test_wild_export_resumes_and_refuses_another_dataset(wild, tmp_path):
    from datagen.shards.export import RECORD, export_extremerotation_wild
    other = _make(tmp_path / "other", seed=1, fov="uniform:45:90")
    dest = tmp_path / "out"
    export_extremerotation_wild(other, dest)
    for split in ("train", "test"):
        (dest / f"{split}_pair_rotation.npy").unlink()  # killed before the end: the npy files come last
    with pytest.raises(DatagenError, match=f"part of an export of another dataset \\({RECORD} differs\\)"):
        export_extremerotation_wild(wild, dest)
    shutil.rmtree(dest)
    s = export_extremerotation_wild(wild, dest)
    with pytest.raises(DatagenError, match="already holds an export"):
        export_extremerotation_wild(wild, dest)
    for split in ("train", "test"):
        (dest / f"{split}_pair_rotation.npy").unlink()
    jpgs = sorted(dest.glob("*/*.jpg"))
    jpgs[3].write_bytes(jpgs[0].read_bytes())  # a stale image under a resumed export's name
    again = export_extremerotation_wild(wild, dest)
    assert again.kept == s.images - 1 and again.pairs == s.pairs
    views = {v["view_id"]: v for v in pq.read_table(wild / "views.parquet").to_pylist()}
    for p in dest.glob("*/*.jpg"):
        assert p.read_bytes() == _view_bytes(wild, views[p.stem])


# --- the calibration table ------------------------------------------------------------------------

def test_calibration_table_and_images(tmp_path):
    d = _make(tmp_path / "cal", fov="uniform:30:100", roll="uniform:-45:45", pitch="uniform:-45:45",
              aspect="choice:4/3,1", portrait=0.5, lens="radial", lens_params=["k1=uniform:-0.1:0.1"])
    dest = tmp_path / "out"
    res = CliRunner().invoke(app, ["export", "calibration", str(d), "--dest", str(dest)])
    assert res.exit_code == 0, res.output
    views = pq.read_table(d / "views.parquet").to_pylist()
    with open(dest / "calibration.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["view_id"] for r in rows] == [v["view_id"] for v in views] and len(rows) == 8 * len(sample_panorama_files())
    assert {(int(r["width"]), int(r["height"])) for r in rows} == {(32, 32), (32, 24), (24, 32)}
    for r, v in zip(rows, views):
        assert r["image"] == f"{v['pano_id']}/{v['view_id']}.jpg" and r["camera_model"] == v["camera_model"]
        for ours, theirs in (("roll_deg", "roll_deg"), ("pitch_deg", "pitch_deg"), ("vfov_deg", "vfov_deg"),
                             ("hfov_deg", "fov_deg"), ("fx", "fx"), ("fy", "fy"), ("cx", "cx"), ("cy", "cy")):
            assert float(r[ours]) == v[theirs], ours  # repr round-trips float64 exactly
        assert (int(r["width"]), int(r["height"])) == (v["width"], v["height"])
        assert [float(x) for x in r["params"].split()] == v["camera_params"] and len(v["camera_params"]) == 2
        assert [float(r[f"gravity_{a}"]) for a in "xyz"] == v["gravity"]
        assert (dest / r["image"]).read_bytes() == _view_bytes(d, v)
    assert len({round(float(r["roll_deg"]), 3) for r in rows}) > 10


def test_calibration_vfov_from_fy_for_pinholes(wild, tmp_path):
    from datagen.shards.export import export_calibration
    s = export_calibration(wild, tmp_path / "out")
    with open(tmp_path / "out" / "calibration.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert s.images == len(rows) == 8 * len(sample_panorama_files())
    err = max(max(abs(float(r["vfov_deg"]) - math.degrees(2 * math.atan(int(r["height"]) / 2 / float(r["fy"])))),
                  abs(float(r["hfov_deg"]) - math.degrees(2 * math.atan(int(r["width"]) / 2 / float(r["fx"])))))
              for r in rows)
    print(f"calibration fov vs 2 atan(size / 2f): max err {err:.1e} deg")
    assert err < 5e-14, err  # float64 round-off: measured 1.4e-14
    assert {r["params"] for r in rows} == {""}
    with pytest.raises(DatagenError, match="already holds an export"):
        export_calibration(wild, tmp_path / "out")


def test_new_exports_never_write_through_a_link(wild, tmp_path):
    """A pano folder of --dest that is a symbolic link: refused with one line (even with --overwrite),
    the folder it points at untouched."""
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "keep.txt").write_text("theirs")
    pano = pq.read_table(wild / "views.parquet").column("pano_id")[0].as_py()
    for fmt in ("extremerotation-wild", "calibration"):
        dest = tmp_path / fmt
        dest.mkdir()
        (dest / pano).symlink_to(elsewhere)
        res = CliRunner().invoke(app, ["export", fmt, str(wild), "--dest", str(dest), "--overwrite"])
        assert res.exit_code == 2 and str(dest / pano) in res.output and "link" in res.output, res.output
        assert sorted(p.name for p in elsewhere.iterdir()) == ["keep.txt"]
        assert sorted(p.name for p in dest.iterdir()) == [pano]


@pytest.mark.parametrize("column, value, what", [
    ("fy", 1.001, r"has fx [0-9.]+ != fy [0-9.]+ \(its intrinsics have one focal length\)"),
    ("cx", 1.0, r"has its principal point \(16\.5, 15\.5\) off the image centre")])
def test_wild_export_refuses_cameras_render_never_draws(wild, tmp_path, column, value, what):
    """Non-square pixels or an off-centre principal point (a hand-edited or foreign views.parquet)."""
    import pyarrow as pa
    from datagen.shards.export import export_extremerotation_wild
    d = tmp_path / "d"
    shutil.copytree(wild, d)
    t = pq.read_table(d / "views.parquet")
    col = t.column(column).to_numpy().copy()
    col = col * value if column == "fy" else col + value  # every view: whichever the pairs use
    pq.write_table(t.set_column(t.schema.get_field_index(column), column, pa.array(col)), d / "views.parquet")
    with pytest.raises(DatagenError, match=what):
        export_extremerotation_wild(d, tmp_path / "out")
    assert not (tmp_path / "out").exists()
