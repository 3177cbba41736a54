"""Overlap as fractions for every pair (pairs.parquet's overlap12 / overlap21) and --overlap-by fraction.

(a) each pair's fractions against a Monte-Carlo oracle in float64 written here (uniform points of
    image 1's pixel area, unprojected with view 1's pinhole K, turned by the pair's rotation, projected
    with view 2's K, counted inside image 2): within 3 of the estimate's own sigma per pair, and the
    z-scores' RMS near 1 (a bias of a fraction of a sigma on every pair shows there), on views with
    per-view fov, aspect, portraits, pitch and roll, same-panorama and cross pairs;
(b) the sample JSONs carry the same fractions;
(c) --overlap-by fraction: every row's class is the thresholds' rule applied here to its own
    fractions; a balanced mix keeps exactly equal counts per class (rows and dataset.json);
(d) the bytes do not depend on the workers or the unit size (both rules);
(e) the default (--overlap-by angle) writes what main wrote before the fractions, column for column
    (a digest of the rows minus overlap12/overlap21, recorded from main at 3377dec);
(f) lenses other than pinhole (radial, kb: every view its own parameters and fov): each pair's
    fractions against a Monte-Carlo oracle through tests/reference_renderer.Lens (no datagen code),
    within 4 sigma plus the grid's measured error; --overlap-by fraction classes them by the
    thresholds; label rows pairing two different models (and a view without a camera: null) as
    pair_overlaps gives each pair alone; bad option values are one line each.

Swapping 12 and 21 in fill_fractions, or a large threshold compared with > instead of >=, fails
(a)/(c) (bench/mutants.py pair-overlap-fractions-swapped, pair-overlap-threshold-strict).
"""
from __future__ import annotations

import functools
import hashlib
import json
import math
import zlib

import numpy as np
import pyarrow.parquet as pq
import pytest

import reference_renderer as ref
from conftest import sample_dir
from datagen import DatagenError
from datagen.pairs import pair_dataset
from datagen.shards.tar import read_shard
from datagen.views.render import render_dataset
from pair_support import street, write_catalog

CAMERAS = dict(fov="uniform:50:110", fov_axis="long", roll="uniform:-40:40", aspect="choice:4/3,2", portrait=0.5,
               pitch="uniform:-35:35")
NEW = ("overlap12", "overlap21")
MC_POINTS = 40_000  # points per pair and direction: sigma <= 0.0025


def _rows(d) -> list[dict]:
    parts = sorted((d / "pairs.parquet").glob("part-*.parquet"))
    return [r for p in parts for r in pq.read_table(p).to_pylist()]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """Views of six panoramas 3 m apart (cross pairs) with per-view cameras, all pinhole."""
    root = tmp_path_factory.mktemp("overlap")
    cat = write_catalog(root / "catalog.csv", street(n=6, spacing=3.0, scenes=2))
    d = root / "views"
    render_dataset(cat, d, views_per_pano=8, size=40, workers=1, progress=False, seed=3, **CAMERAS)
    return d


def _pair(src, dst, **kw):
    import shutil
    shutil.copytree(src, dst)
    kw = dict(dict(max_translation=4.0, pairs_per_pano=20, cross_pairs_per_pano=20, test_pairs=20, shard_size=16,
                   workers=1, progress=False), **kw)
    return pair_dataset(dst, **kw)


@pytest.fixture(scope="module")
def by_angle(rendered, tmp_path_factory):
    d = tmp_path_factory.mktemp("angle") / "d"
    _pair(rendered, d)
    return d


def _mc(r: dict, one: str, two: str, rot: np.ndarray, rng) -> tuple[float, float]:
    """(share, sigma) of image `one` whose rays land inside image `two`, by uniform points."""
    w1, h1 = r[f"width{one}"], r[f"height{one}"]
    u = rng.uniform(-0.5, w1 - 0.5, MC_POINTS)
    v = rng.uniform(-0.5, h1 - 0.5, MC_POINTS)
    d1 = np.stack([(u - r[f"cx{one}"]) / r[f"fx{one}"], (v - r[f"cy{one}"]) / r[f"fy{one}"], np.ones_like(u)])
    d2 = rot @ d1
    z = d2[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u2 = r[f"fx{two}"] * d2[0] / z + r[f"cx{two}"]
        v2 = r[f"fy{two}"] * d2[1] / z + r[f"cy{two}"]
    inside = (z > 0) & (u2 >= -0.5) & (u2 < r[f"width{two}"] - 0.5) & (v2 >= -0.5) & (v2 < r[f"height{two}"] - 0.5)
    p = float(inside.mean())
    return p, math.sqrt(max(p * (1 - p), 1.0 / MC_POINTS) / MC_POINTS)


def test_fractions_against_monte_carlo(by_angle):
    rows = _rows(by_angle)
    kinds = {r["pano1"] == r["pano2"] for r in rows}
    assert kinds == {True, False}, "needs same-panorama and cross pairs"
    assert len({(r["width1"], r["height1"]) for r in rows}) >= 3 and any(abs(r["roll1_deg"]) > 10 for r in rows)
    rng = np.random.default_rng(12)
    z = []
    for r in rows:
        rot = np.asarray(r["rotation"], np.float64).reshape(3, 3)  # camera 1 -> camera 2
        for got, (one, two, m) in ((r["overlap12"], ("1", "2", rot)), (r["overlap21"], ("2", "1", rot.T))):
            p, sigma = _mc(r, one, two, m, rng)
            assert abs(got - p) <= 4 * sigma, (r["pair_id"], one, got, p, sigma)  # ~100 directions: 4, not 3
            if 0.02 < p < 0.98:  # a partial overlap: the z-score is a standard normal's
                z.append((got - p) / sigma)
            else:  # all or nothing: exactly so here too (no point near an edge)
                assert got == pytest.approx(p, abs=3 * sigma)
    assert len(z) >= 40, f"only {len(z)} directions with partial overlap"
    rms = float(np.sqrt(np.mean(np.square(z))))
    print(f"{len(z)} partial directions of {2 * len(rows)}, z rms {rms:.3f}, max |z| {np.max(np.abs(z)):.2f}")
    assert 0.7 < rms < 1.3, rms  # measured 0.85-1.05 over MC seeds 2, 3, 4, 12 (sd of the RMS of 98: ~0.07)


def test_sample_jsons_carry_the_fractions(by_angle):
    rows = {r["pair_id"]: r for r in _rows(by_angle)}
    n = 0
    for tar in sorted((by_angle / "pairs").glob("*.tar")):
        for key, parts in read_shard(tar):
            m = json.loads(parts["json"])
            assert (m["overlap12"], m["overlap21"]) == (rows[key]["overlap12"], rows[key]["overlap21"])
            n += 1
    assert n == len(rows)


def _classes(r, large, none):
    lo, hi = min(r["overlap12"], r["overlap21"]), max(r["overlap12"], r["overlap21"])
    return "large" if lo >= large else "none" if hi <= none else "small"


@pytest.mark.parametrize("thresholds,large,none", [(None, 0.5, 0.0), ("large=0.35,none=0.1", 0.35, 0.1)])
def test_class_by_fraction_follows_the_thresholds(rendered, tmp_path, thresholds, large, none):
    d = tmp_path / "d"
    _pair(rendered, d, overlap_by="fraction", overlap_thresholds=thresholds)
    rows = _rows(d)
    got = [r["overlap"] for r in rows]
    assert got == [_classes(r, large, none) for r in rows]
    assert set(got) == {"large", "small", "none"}
    params = json.loads((d / "dataset.json").read_text())["pair"]["params"]
    assert params["overlap_by"] == "fraction" and params["overlap_thresholds"] == {"large": large, "none": none}


def test_fraction_rule_with_a_balanced_mix_keeps_exact_counts(rendered, tmp_path):
    d = tmp_path / "d"
    s = _pair(rendered, d, overlap_by="fraction", overlap_mix="balanced", pairs_per_pano=28, cross_pairs_per_pano=80,
              overlap_thresholds="large=0.3,none=0")  # large by 0.5 is rare among these cameras
    rows = _rows(d)
    for split in ("train", "test"):
        for kind in ("same", "cross"):
            have = [r["overlap"] for r in rows
                    if r["split"] == split and (r["pano1"] == r["pano2"]) == (kind == "same")]
            n = {c: have.count(c) for c in ("large", "small", "none")}
            assert n == s.counts[split][kind]
            # train: exactly equal; test: --test-pairs scales its cells by largest remainders (one apart)
            assert max(n.values()) - min(n.values()) <= (split == "test"), (split, kind, n)
    assert min(s.counts["train"]["same"].values()) >= 4 and min(s.counts["train"]["cross"].values()) >= 4, s.counts
    assert [r["overlap"] for r in rows] == [_classes(r, 0.3, 0.0) for r in rows]


def _digest(d) -> str:
    """sha256 of every row of pairs.parquet and every sample (JSON keys, image bytes), minus the fractions."""
    sha = hashlib.sha256()
    for p in sorted((d / "pairs.parquet").glob("part-*.parquet")):
        t = pq.read_table(p)
        sha.update(json.dumps(t.drop_columns([c for c in NEW if c in t.column_names]).to_pylist()).encode())
    for tar in sorted((d / "pairs").glob("*.tar")):
        for key, parts in read_shard(tar):
            m = {k: v for k, v in json.loads(parts["json"]).items() if k not in NEW}
            sha.update(json.dumps([key, m]).encode() + parts["img1.jpg"] + parts["img2.jpg"])
    return sha.hexdigest()


@pytest.mark.parametrize("rule", ["angle", "fraction"])
def test_bytes_do_not_depend_on_workers_or_units(rendered, tmp_path, rule):
    docs = []
    for name, kw in (("a", dict(workers=1)), ("b", dict(workers=2, unit_views=10, bucket_pairs=100))):
        d = tmp_path / name
        _pair(rendered, d, overlap_by=rule, **kw)
        doc = json.loads((d / "dataset.json").read_text())["pair"]
        docs.append((doc["pairs_parquet"]["sha256"], [(s["path"], s["sha256"]) for s in doc["shards"]]))
    assert docs[0] == docs[1]


# main at 3377dec (before the fractions), this fixture's `by_angle` run: every column but the new two
MAIN_DIGEST = "b5c5d8116a25cfbe5a31932b74445b081bfffc49d2f46a74cb4a2ba37e9ebb8d"


def test_default_rule_writes_what_main_wrote(by_angle):
    rows = _rows(by_angle)
    assert all(r["overlap"] == ("large" if r["angle_deg"] < 45 else "small" if r["angle_deg"] <= 90 else "none")
               for r in rows)
    assert "overlap_by" not in json.loads((by_angle / "dataset.json").read_text())["pair"]["params"]
    assert _digest(by_angle) == MAIN_DIGEST


# every view its own lens parameters and fov, portraits and roll: the grid method for each pair
LENSES = {
    "radial": dict(lens="radial", lens_params=["k1=uniform:-0.2:0", "k2=uniform:0:0.03"], fov="uniform:60:95",
                   lens_fit="shrink"),
    "kb": dict(lens="kb", lens_params=["k1=uniform:0:0.04", "k2=uniform:0:0.004"], fov="uniform:100:180"),
}
LENS_MC_POINTS = 12_000
# The grid's own error (32 cells, against 256) on these rows: max 5.4e-4 (radial, its fold kept
# outside the frame by lens_fit shrink), 1.0e-3 (kb, black corners). Where a fold cuts the frame the
# grid converges slowly (docs/renderer.md): 6.5e-3 radial, 1.8e-2 kb on such views.
GRID_ERR = {"radial": 1.5e-3, "kb": 2.5e-3}


@pytest.fixture(scope="module", params=list(LENSES))
def lens_views(request, tmp_path_factory):
    d = tmp_path_factory.mktemp("lens") / "v"
    render_dataset(sample_dir(), d, views_per_pano=5, size=40, workers=1, progress=False, seed=4, roll="uniform:-30:30",
                   aspect="choice:4/3", portrait=0.5, **LENSES[request.param])
    return request.param, d


@functools.lru_cache(maxsize=None)
def _ref_lens(model, params, fx, fy, width, height) -> ref.Lens:
    return ref.Lens(model, params, f=fx, fy=fy, width=width, height=height)


@functools.lru_cache(maxsize=None)
def _ref_rays(key: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Rays of LENS_MC_POINTS uniform points of a view's image through its reference lens (drawn once
    per view, seeded by the view's camera)."""
    lens = _ref_lens(*key)
    rng = np.random.default_rng(zlib.crc32(repr(key).encode()))
    return lens.rays(rng.uniform(0.0, lens.width, LENS_MC_POINTS), rng.uniform(0.0, lens.height, LENS_MC_POINTS))


def _mc_lens(r: dict, one: str, two: str, rot: np.ndarray) -> tuple[float, float]:
    """(share, sigma) of image `one`'s valid pixels whose rays land inside image `two`, by uniform
    points through the reference lens (tests/reference_renderer.Lens: no datagen code)."""
    keys = {}
    for k in (one, two):
        assert r[f"cx{k}"] == (r[f"width{k}"] - 1) / 2 and r[f"cy{k}"] == (r[f"height{k}"] - 1) / 2  # Lens's centre
        keys[k] = (r[f"camera{k}_model"], tuple(r[f"camera{k}_params"]), r[f"fx{k}"], r[f"fy{k}"], r[f"width{k}"],
                   r[f"height{k}"])
    d, ok = _ref_rays(keys[one])
    l2 = _ref_lens(*keys[two])
    uu, vv, ok2 = l2.project(d @ rot.T)
    inside = ok & ok2 & (uu >= 0) & (uu < l2.width) & (vv >= 0) & (vv < l2.height)
    n = int(ok.sum())
    p = float(inside.sum() / n)
    return p, math.sqrt(max(p * (1 - p), 1.0 / n) / n)


def test_other_lenses_against_monte_carlo(lens_views, tmp_path):
    model, views = lens_views
    d = tmp_path / "d"
    _pair(views, d, pairs_per_pano=10, test_pairs=4, max_translation=None, cross_pairs_per_pano=None)
    rows = _rows(d)
    assert {r["camera1_model"] for r in rows} == {model} and len({tuple(r["camera1_params"]) for r in rows}) > 5
    partial, worst = 0, 0.0
    for r in rows:
        rot = np.asarray(r["rotation"], np.float64).reshape(3, 3)
        for got, (one, two, m) in ((r["overlap12"], ("1", "2", rot)), (r["overlap21"], ("2", "1", rot.T))):
            p, sigma = _mc_lens(r, one, two, m)
            assert abs(got - p) <= 4 * sigma + GRID_ERR[model], (r["pair_id"], one, got, p, sigma)
            partial += 0.02 < p < 0.98
            worst = max(worst, abs(got - p) / sigma)
    print(f"{model}: {partial} partial directions of {2 * len(rows)}, max |z| {worst:.2f}")
    assert partial >= 10, partial


def test_other_lenses_by_fraction(lens_views, tmp_path):
    _, views = lens_views
    d = tmp_path / "d"
    _pair(views, d, overlap_by="fraction", overlap_thresholds="large=0.4,none=0.05", pairs_per_pano=10, test_pairs=4,
          max_translation=None, cross_pairs_per_pano=None)
    rows = _rows(d)
    got = [r["overlap"] for r in rows]
    assert got == [_classes(r, 0.4, 0.05) for r in rows]
    assert len(set(got)) >= 2, got


def test_fractions_of_mixed_lens_pairs():
    """Label rows pairing different models (and a view without a camera): each pair as pair_overlaps
    gives it alone, by the exact method for two pinholes and the grid otherwise; null without a camera."""
    import pyarrow as pa
    from datagen.cameras import KannalaBrandt, Pinhole, Radial
    from datagen.cameras.overlap import Cameras, pair_overlaps
    from datagen.pairs.fractions import pair_fractions
    cams = [Pinhole.from_fov(48, 36, 80.0), Radial.from_fov(36, 48, 70.0, params=(-0.1, 0.01)),
            KannalaBrandt.from_fov(40, 40, 170.0, params=(0.02, 0.0, 0.0, 0.0)), Pinhole.from_fov(40, 40, 60.0)]
    pairs = [(0, 1), (1, 2), (2, 0), (0, 3), (2, 2), (1, None)]
    rng = np.random.default_rng(3)
    rot = [np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in pairs]
    rot = [q * np.sign(np.linalg.det(q)) for q in rot]
    rot = [np.linalg.matrix_power(q, 1) if q[2, 2] > 0 else -q @ np.diag([1, 1, 1]) for q in rot]
    cols = {"rotation": pa.array([q.reshape(-1).tolist() for q in rot], pa.list_(pa.float64()))}
    for k, side in (("1", [p[0] for p in pairs]), ("2", [p[1] for p in pairs])):
        c = [None if i is None else cams[i] for i in side]
        cols[f"camera{k}_model"] = pa.array([x and x.model for x in c], pa.string())
        for n in ("width", "height", "fx", "fy", "cx", "cy"):
            cols[f"{n}{k}"] = pa.array([x and getattr(x, n) for x in c])
        cols[f"camera{k}_params"] = pa.array([x and list(x.params) for x in c], pa.list_(pa.float64()))
    o12, o21, ok = pair_fractions(cols)
    assert ok.tolist() == [True] * 5 + [False] and np.isnan(o12[5]) and np.isnan(o21[5])
    for j, (a, b) in enumerate(pairs[:5]):
        want = pair_overlaps(Cameras.from_cameras([cams[a]]), Cameras.from_cameras([cams[b]]), rot[j][None],
                             method="exact" if cams[a].model == cams[b].model == "pinhole" else "grid")
        assert (o12[j], o21[j]) == (want[0][0], want[1][0]), j
    assert 0 < o12[:5].max() and o12[:5].min() < 1
    # a row whose model is there but one intrinsic is null: null too, from Arrow (an integer column
    # with a null reads as float NaN) and from a Python list (objects, compared with None)
    widths = [None] + cols["width2"].to_pylist()[1:]
    for width2 in (pa.array(widths, pa.int64()), widths):
        p12, p21, ok = pair_fractions(dict(cols, width2=width2))
        assert ok.tolist() == [False] + [True] * 4 + [False] and np.isnan(p12[0]) and np.isnan(p21[0])
        assert np.array_equal(p12[1:5], o12[1:5]) and np.array_equal(p21[1:5], o21[1:5])


@pytest.mark.parametrize("kw,msg", [
    (dict(overlap_by="area"), r"--overlap-by 'area': expected one of angle, fraction"),
    (dict(overlap_thresholds="large=0.5"), r"--overlap-thresholds needs --overlap-by fraction"),
    (dict(overlap_by="fraction", overlap_thresholds="large=0.2,none=0.3"), r"need 0 <= none < large <= 1"),
    (dict(overlap_by="fraction", overlap_thresholds="big=0.2"), r"expected large=T,none=T"),
    (dict(overlap_by="fraction", overlap_thresholds="large=x"), r"not a number"),
    (dict(overlap_by="fraction", overlap_thresholds="large=0.5,large=0.6"), r"large given twice"),
    (dict(overlap_mix="large=1,large=2"), r"--overlap-mix 'large=1,large=2': large given twice"),
    (dict(overlap_mix="big=1"), r"expected natural, balanced, angle:W or large=W,small=W,none=W"),
])
def test_bad_options_are_one_line(tmp_path, kw, msg):
    with pytest.raises(DatagenError, match=msg):
        pair_dataset(tmp_path / "nothing", workers=1, progress=False, **kw)
