"""`datagen pair`: selection, labels against independent recomputation, splits, shards, bad input."""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy.spatial.transform import Rotation

from datagen import DatagenError, FORMAT_VERSION
from datagen.pairs import pair_views
from datagen.pairs.options import parse_overlap_mix
from datagen.pairs.stage import pair_dataset
from datagen.shards import manifest
from datagen.shards.layout import VIEW_SCHEMA
from datagen.shards.manifest import read_views
from datagen.shards.tar import read_shard
from pair_support import load_pairs, make_views_dir, parquet_bytes, street, views_table


# --- label recomputation, independent of datagen.geometry ---

def _enu_flat(lat, lon, alt, lat0, lon0, alt0):
    """Local tangent-plane approximation (good to ~1e-6 relative over metres)."""
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    phi = math.radians(lat0)
    rn = a / math.sqrt(1 - e2 * math.sin(phi) ** 2)
    rm = rn * (1 - e2) / (1 - e2 * math.sin(phi) ** 2)
    return np.array([math.radians(lon - lon0) * rn * math.cos(phi), math.radians(lat - lat0) * rm, alt - alt0])


def cam_to_world_indep(world_yaw, pitch):
    # camera axes x right, y down, z forward; world x east, y down, z north.
    # yaw turns right about the down axis (+y); pitch up about the camera's x axis: R = Ry(yaw) Rx(pitch)
    return Rotation.from_euler("YX", [world_yaw, pitch], degrees=True).as_matrix()


def check_labels(rec, pos_of=None):
    c1 = cam_to_world_indep(rec["world_yaw1_deg"], rec["pitch1_deg"])
    c2 = cam_to_world_indep(rec["world_yaw2_deg"], rec["pitch2_deg"])
    R = c2.T @ c1  # camera-1 coordinates -> world -> camera-2 coordinates
    np.testing.assert_allclose(np.reshape(rec["rotation"], (3, 3)), R, atol=1e-9)
    ang = np.degrees(Rotation.from_matrix(R).magnitude())
    assert rec["angle_deg"] == pytest.approx(ang, abs=1e-6)
    assert rec["overlap"] == ("large" if ang < 45 else "small" if ang <= 90 else "none")
    ry = (rec["world_yaw2_deg"] - rec["world_yaw1_deg"] + 180) % 360 - 180
    assert rec["rel_yaw_deg"] == pytest.approx(ry, abs=1e-9)
    assert rec["rel_yaw_bin"] == int(math.floor(ry + 180)) % 360
    assert rec["pitch1_bin"] == int(math.floor(rec["pitch1_deg"] + 180))
    assert rec["pitch2_bin"] == int(math.floor(rec["pitch2_deg"] + 180))
    if pos_of is None or rec["pano1"] == rec["pano2"]:
        assert rec["translation_m"] == 0 and rec["translation"] == [0, 0, 0]
        return
    d_enu = pos_of[rec["pano2"]] - pos_of[rec["pano1"]]
    d_world = np.array([d_enu[0], -d_enu[2], d_enu[1]])  # east, down, north
    np.testing.assert_allclose(rec["translation"], c1.T @ d_world, atol=2e-3)
    assert rec["translation_m"] == pytest.approx(np.linalg.norm(d_enu), abs=2e-3)


def test_same_pano_labels_and_no_duplicates(tmp_path):
    d = make_views_dir(tmp_path, street(n=4, scenes=4), views_per_pano=10, pitch_max=45)
    s = pair_dataset(d, pairs_per_pano=20, test_pairs=10, shard_size=7, workers=1, progress=False)
    recs = load_pairs(d)
    assert len(recs) == s.pairs > 0
    seen = set()
    for r in recs:
        assert r["pano1"] == r["pano2"] and r["view1"] != r["view2"]
        key = frozenset((r["view1"], r["view2"]))
        assert key not in seen
        seen.add(key)
        check_labels(r)
    # the yaw columns are panorama-frame, the world yaws add the heading
    views = {v["view_id"]: v for v in pq.read_table(d / "views.parquet").to_pylist()}
    for r in recs:
        v = views[r["view1"]]
        assert r["yaw1_deg"] == v["yaw_deg"] and r["world_yaw1_deg"] == v["world_yaw_deg"]
    assert any(v["heading_deg"] != 0 for v in views.values())


@pytest.mark.parametrize("latlon", [False, True])
def test_cross_pano_labels_thresholds_and_split(tmp_path, latlon):
    rows = street(n=12, spacing=4.0, scenes=4, latlon=latlon)
    d = make_views_dir(tmp_path, rows, views_per_pano=6)
    s = pair_dataset(d, max_translation=10, min_translation=3, pairs_per_pano=5, cross_pairs_per_pano=6,
                     test_pairs=20, test_scenes="s3", shard_size=16, workers=1, progress=False)
    recs = load_pairs(d)
    if latlon:
        lat0 = np.mean([r["lat"] for r in rows])
        lon0 = np.mean([r["lon"] for r in rows])
        alt0 = np.mean([r["alt_m"] for r in rows])
        pos_of = {r["pano_id"]: _enu_flat(r["lat"], r["lon"], r["alt_m"], lat0, lon0, alt0) for r in rows}
    else:
        pos_of = {r["pano_id"]: np.array([r["x_m"], r["y_m"], r["z_m"]]) for r in rows}
    cross = [r for r in recs if r["pano1"] != r["pano2"]]
    assert cross and len(cross) < len(recs)
    for r in recs:
        check_labels(r, pos_of)
    for r in cross:
        assert 3 - 1e-9 <= r["translation_m"] <= 10 + 1e-9
    # every neighbour within range at 4 m spacing (4 and 8 m) shows up; 12 m never
    pano_pairs = {frozenset((r["pano1"], r["pano2"])) for r in cross}
    assert all(abs(int(a[1:]) - int(b[1:])) in (1, 2) for a, b in pano_pairs)
    assert any(abs(int(a[1:]) - int(b[1:])) == 2 for a, b in pano_pairs)
    # split: scene s3 only in test, no cross pair straddles, no panorama in both
    assert s.test_scenes == ["s3"]
    split_of_scene, split_of_pano = {}, {}
    for r in recs:
        for sc, pa_ in ((r["scene1"], r["pano1"]), (r["scene2"], r["pano2"])):
            assert split_of_scene.setdefault(sc, r["split"]) == r["split"]
            assert split_of_pano.setdefault(pa_, r["split"]) == r["split"]
    assert split_of_scene["s3"] == "test" and {k for k, v in split_of_scene.items() if v == "test"} == {"s3"}
    assert sum(r["split"] == "test" for r in recs) == 20


def _views(P: int, V: int, rng, east=None) -> pa.Table:
    """A views table (views.parquet's columns) of P panoramas x V views; positions along a line."""
    n = P * V
    cols = {"view_id": [f"p{p}-{v}" for p in range(P) for v in range(V)],
            "pano_id": np.repeat([f"p{p}" for p in range(P)], V).tolist(),
            "world_yaw_deg": rng.uniform(-180, 180, n), "pitch_deg": rng.uniform(-30, 30, n),
            "roll_deg": np.zeros(n), "yaw_deg": np.zeros(n), "heading_deg": np.zeros(n),
            "east_m": np.repeat(np.zeros(P) if east is None else east, V), "north_m": np.zeros(n),
            "up_m": np.zeros(n), "shard": ["views/views-000000.tar"] * n, "offset": np.arange(n) * 512,
            "size": np.full(n, 500), "crc32": np.zeros(n, np.int64)}
    return pa.table({f.name: pa.array(cols[f.name], f.type) for f in VIEW_SCHEMA if f.name in cols})


def test_pairs_are_row_order_independent_and_default_counts():
    rng = np.random.default_rng(1)
    P, V = 30, 12
    views = _views(P, V, rng, east=np.arange(P) * 3.0)
    a = pair_views(views, max_translation=7, test_pairs=50, seed=3).table
    perm = rng.permutation(P * V)
    b = pair_views(views.take(perm), max_translation=7, test_pairs=50, seed=3).table
    assert a.equals(b)  # the same pairs in the same order, whatever order the rows come in
    c = pair_views(views, max_translation=7, test_pairs=50, seed=4).table
    assert sorted(zip(*(c.column(k).to_pylist() for k in ("view1", "view2")))) != \
        sorted(zip(*(a.column(k).to_pylist() for k in ("view1", "view2"))))
    t = a.to_pydict()
    same = np.array(t["pano1"]) == np.array(t["pano2"])
    train = np.array(t["split"]) == "train"
    # default: 5 x views per panorama of each kind, for the training panoramas
    n_train_panos = len(set(np.array(t["pano1"])[train]))
    assert (same & train).sum() == 5 * V * n_train_panos
    assert (~same & train).sum() >= 0.9 * 5 * V * n_train_panos
    assert (~train).sum() == 50


@pytest.mark.parametrize("mix", ["balanced", "large=1,small=1,none=0", "large=2,small=1,none=1"])
def test_overlap_mix_shares(mix):
    rng = np.random.default_rng(2)
    views = _views(20, 40, rng)
    overlap = np.array(pair_views(views, overlap_mix=mix, pairs_per_pano=60, test_pairs=0).table.column("overlap"))
    counts = np.array([(overlap == c).sum() for c in ("large", "small", "none")])
    w = np.array(list(parse_overlap_mix(mix).values()))
    assert counts.sum() > 300
    np.testing.assert_allclose(counts / counts.sum(), w, atol=0.01)
    if mix == "balanced":
        assert counts.max() - counts.min() <= 1
    nat = np.array(pair_views(views, pairs_per_pano=60, test_pairs=0).table.column("overlap"))
    # the natural share of large is ~0.2 here (all pairs: 0.198), the mixes ask 1/3 or more
    assert (nat == "large").mean() < 0.27  # so the mix really changed the shares


def test_overlap_mix_parse_errors():
    for bad in ["large=1,huge=2", "large=x", "large=-1", "large=0,small=0,none=0", "bogus", "large=1,large=2"]:
        with pytest.raises(DatagenError, match="overlap-mix"):
            parse_overlap_mix(bad)


def test_determinism_workers_and_bytes(tmp_path, street_dir):
    import shutil
    outs = []
    for i, workers in enumerate((1, 2)):
        d = tmp_path / f"w{workers}"
        shutil.copytree(street_dir, d)
        for extra in ("pairs", "pairs.parquet"):
            assert not (d / extra).exists()
        pair_dataset(d, max_translation=10, pairs_per_pano=8, cross_pairs_per_pano=8, test_pairs=30,
                     shard_size=40, workers=workers, progress=False, seed=5)
        outs.append(d)
    a, b = outs
    assert parquet_bytes(a) == parquet_bytes(b)
    names = sorted(p.name for p in (a / "pairs").iterdir())
    assert names == sorted(p.name for p in (b / "pairs").iterdir()) and len(names) > 2
    for n in names:
        assert (a / "pairs" / n).read_bytes() == (b / "pairs" / n).read_bytes()
    # shard sizes equal except the last of each split; recorded checksums match
    recs = load_pairs(a)
    sec = manifest.read_dataset(a)["pair"]
    for split in ("train", "test"):
        counts = [s["count"] for s in sec["shards"] if s["split"] == split]
        assert counts and all(c == 40 for c in counts[:-1]) and 0 < counts[-1] <= 40
        assert sum(counts) == sum(r["split"] == split for r in recs)
    for s in sec["shards"]:
        assert hashlib.sha256((a / s["path"]).read_bytes()).hexdigest() == s["sha256"]
    # image bytes equal the view bytes; sample JSON equals the parquet row; shard/index point to it
    views = {v["view_id"]: v for v in pq.read_table(a / "views.parquet").to_pylist()}

    def view_bytes(vid):
        v = views[vid]
        with open(a / v["shard"], "rb") as f:
            f.seek(v["offset"])
            return f.read(v["size"])

    by_id = {r["pair_id"]: r for r in recs}
    for s in sec["shards"]:
        for idx, (key, parts) in enumerate(read_shard(a / s["path"])):
            r = by_id[key]
            assert r["shard"] == s["path"] and r["index"] == idx
            assert parts["img1.jpg"] == view_bytes(r["view1"]) and parts["img2.jpg"] == view_bytes(r["view2"])
            js = json.loads(parts["json"])
            assert js["rotation"] == pytest.approx(r["rotation"]) and js["view1"] == r["view1"]
            assert set(js) >= {"rel_yaw_bin", "pitch1_bin", "pitch2_bin", "overlap", "translation_m"}
    # globally shuffled: the first training shard mixes panoramas and kinds
    first = [r for r in recs if r["shard"] == "pairs/train-000000.tar"]
    assert len({r["pano1"] for r in first}) > 3
    assert 0 < sum(r["pano1"] != r["pano2"] for r in first) < len(first)
    # another seed changes the output
    c = tmp_path / "seed6"
    shutil.copytree(street_dir, c)
    pair_dataset(c, max_translation=10, pairs_per_pano=8, cross_pairs_per_pano=8, test_pairs=30,
                 shard_size=40, workers=1, progress=False, seed=6)
    assert parquet_bytes(c) != parquet_bytes(a)


def test_rerun_skips_and_refuses_different_data(tmp_path, street_dir):
    import shutil
    d = tmp_path / "d"
    shutil.copytree(street_dir, d)
    kw = dict(pairs_per_pano=8, test_pairs=10, shard_size=30, workers=1, progress=False)
    s1 = pair_dataset(d, **kw)
    assert s1.shards_written > 1 and s1.shards_skipped == 0
    first = sorted((d / "pairs").iterdir())
    before = {p.name: p.read_bytes() for p in first}
    first[0].unlink()  # as if interrupted before this shard
    s2 = pair_dataset(d, **kw)
    assert s2.shards_written == 1 and s2.shards_skipped == len(before) - 1
    assert {p.name: p.read_bytes() for p in (d / "pairs").iterdir()} == before
    with pytest.raises(DatagenError, match="already holds different pair data"):
        pair_dataset(d, **dict(kw, seed=1))
    s3 = pair_dataset(d, **dict(kw, seed=1, shard_size=1000), overwrite=True)
    assert s3.shards_skipped == 0
    assert sorted(p.name for p in (d / "pairs").iterdir()) == ["test-000000.tar", "train-000000.tar"]


def test_small_data_reports_test_shortfall(tmp_path):
    d = make_views_dir(tmp_path, street(n=3, scenes=3), views_per_pano=4)
    s = pair_dataset(d, test_pairs=1000, workers=1, progress=False)
    assert s.total("test") == 6 and s.total("train") == 12
    assert any("only 6 test pairs" in n for n in s.notes)
    assert manifest.read_dataset(d)["pair"]["notes"] == s.notes


def _rewrite_views(d: Path, fn, meta=None):
    t = pq.read_table(d / "views.parquet")
    rows = t.to_pylist()
    for r in rows:
        fn(r)
    new = pa.Table.from_pylist(rows)
    if meta is None:
        manifest.write_table(d / "views.parquet", new, kind="views")
    else:
        pq.write_table(new.replace_schema_metadata(meta), d / "views.parquet")


def test_bad_inputs(tmp_path):
    import shutil
    base = make_views_dir(tmp_path / "base", street(n=4, scenes=2), views_per_pano=4)

    def fresh(name):
        d = tmp_path / name
        shutil.copytree(base, d)
        return d

    kw = dict(workers=1, progress=False)
    with pytest.raises(DatagenError, match=r"views\.parquet: does not exist"):
        pair_dataset(tmp_path / "nothing", **kw)
    from typer.testing import CliRunner
    from datagen.cli import app
    res = CliRunner().invoke(app, ["pair", str(tmp_path / "nothing")])
    assert res.exit_code == 2 and "error:" in res.output and "views.parquet: does not exist" in res.output
    d = fresh("nan")
    _rewrite_views(d, lambda r: r.update(east_m=math.nan) if r["pano_id"] == "p01" else None)
    with pytest.raises(DatagenError, match=r"views\.parquet: panorama 'p01' has no position"):
        pair_dataset(d, max_translation=10, **kw)
    pair_dataset(d, **kw)  # same-panorama pairs need no positions
    d = fresh("heading")
    _rewrite_views(d, lambda r: r.update(heading_deg=400.0) if r["pano_id"] == "p02" else None)
    with pytest.raises(DatagenError, match=r"views\.parquet: heading_deg 400.*outside \[-360, 360\]"):
        pair_dataset(d, **kw)
    d = fresh("version")
    _rewrite_views(d, lambda r: None, meta={b"datagen_format_version": str(FORMAT_VERSION + 1).encode(),
                                           b"datagen_kind": b"views"})
    with pytest.raises(DatagenError, match=r"views\.parquet: written by format version"):
        pair_dataset(d, **kw)
    d = fresh("stale")
    (d / "pairs").mkdir()
    (d / "pairs" / "train-000000.tar").write_bytes(b"not ours")
    with pytest.raises(DatagenError, match="already holds different pair data"):
        pair_dataset(d, **kw)
    pair_dataset(d, overwrite=True, **kw)
    for bad, match in ((dict(test_scenes="1.5"), "fraction"), (dict(test_scenes="nope"), "unknown scene"),
                       (dict(min_translation=2), "needs --max-translation"), (dict(shard_size=0), "shard-size"),
                       (dict(max_translation=-1), "max-translation")):
        with pytest.raises(DatagenError, match=match):
            pair_dataset(fresh(f"opt{len(list(tmp_path.iterdir()))}"), **kw, **bad)
    # the readers agree with what the fixture wrote
    assert set(read_views(base)["view_id"]) == {f"p{i:02d}-{k:03d}" for i in range(4) for k in range(4)}


# --- no silent wrong data (issue 9, items 6, 7, 11, 12) ---

def pair_cli(*args):
    from typer.testing import CliRunner
    from datagen.cli import app
    return CliRunner().invoke(app, ["pair", *map(str, args)])


def _no_pair_output(d: Path) -> bool:
    doc = json.loads((d / "dataset.json").read_text())
    return "pair" not in doc and not (d / "pairs.parquet").exists() and not list((d / "pairs").glob("*"))


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete"])
def test_changed_view_shard_is_refused(tmp_path, street_dir, damage):
    """A view shard altered after render (same size or not) stops `pair` before anything is written."""
    import shutil
    d = tmp_path / "d"
    shutil.copytree(street_dir, d)
    rel = "views/views-000002.tar"
    view = next(r for r in pq.read_table(d / "views.parquet").to_pylist() if r["shard"] == rel)
    data = bytearray((d / rel).read_bytes())
    if damage == "flip":  # one bit inside a JPEG: markers, size and offsets all still agree
        data[view["offset"] + view["size"] // 2] ^= 0x01
        (d / rel).write_bytes(bytes(data))
        why = "changed since render: sha256 differs; rerun datagen render"
    elif damage == "truncate":
        (d / rel).write_bytes(bytes(data[:-512]))
        why = f"changed since render: {len(data) - 512} bytes, dataset.json records {len(data)}"
    else:
        (d / rel).unlink()
        why = "missing since render"
    res = pair_cli(d, "--workers", 2, "--pairs-per-pano", 8, "--test-pairs", 10, "--shard-size", 20)
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and str(d / rel) in lines[0] and why in lines[0], res.output
    assert _no_pair_output(d)


def test_view_shard_changed_before_a_resume(tmp_path, street_dir):
    """Resuming still checks the view shards the remaining pair shards copy from."""
    import shutil
    d = tmp_path / "d"
    shutil.copytree(street_dir, d)
    kw = dict(pairs_per_pano=8, test_pairs=10, shard_size=30, workers=1, progress=False)
    pair_dataset(d, **kw)
    shard = sorted((d / "pairs").iterdir())[0]
    shard.unlink()  # as if interrupted before it
    row = next(r for r in load_pairs(d) if r["shard"] == f"pairs/{shard.name}")
    rel = next(v["shard"] for v in pq.read_table(d / "views.parquet").to_pylist() if v["view_id"] == row["view1"])
    data = bytearray((d / rel).read_bytes())
    data[len(data) // 3] ^= 0xFF
    (d / rel).write_bytes(bytes(data))
    with pytest.raises(DatagenError, match=rf"{rel}: changed since render: sha256 differs"):
        pair_dataset(d, **kw)
    assert not shard.exists()
    # nothing left to write: nothing to copy, so the (damaged) view shards are not read
    d2 = tmp_path / "d2"
    shutil.copytree(street_dir, d2)
    pair_dataset(d2, **kw)
    (d2 / rel).write_bytes(bytes(data))
    assert pair_dataset(d2, **kw).shards_written == 0


def test_view_shard_without_a_record_is_refused(tmp_path, street_dir):
    import shutil
    d = tmp_path / "d"
    shutil.copytree(street_dir, d)
    doc = json.loads((d / "dataset.json").read_text())
    doc["render"]["shards"] = [s for s in doc["render"]["shards"] if s["path"] != "views/views-000001.tar"]
    (d / "dataset.json").write_text(json.dumps(doc))
    res = pair_cli(d, "--workers", 1)
    assert res.exit_code == 2 and "views-000001.tar: no size/sha256 recorded" in res.output, res.output


@pytest.mark.parametrize("section", [None, {"status": "writing"}])
def test_unfinished_render_is_refused(tmp_path, street_dir, section):
    """views.parquet without a finished render section (a render killed after its merge) is refused."""
    import shutil
    d = tmp_path / "d"
    shutil.copytree(street_dir, d)
    doc = json.loads((d / "dataset.json").read_text())
    if section is None:
        del doc["render"]
    else:
        doc["render"].update(section)
    (d / "dataset.json").write_text(json.dumps(doc))
    res = pair_cli(d, "--workers", 1)
    assert res.exit_code == 2, res.output
    assert "dataset.json: the render stage did not finish" in res.output and "rerun `datagen render`" in res.output
    assert len(res.output.strip().splitlines()) == 1
    assert _no_pair_output(d)
    (d / "dataset.json").unlink()
    res = pair_cli(d, "--workers", 1)
    assert res.exit_code == 2 and "the render stage did not finish" in res.output, res.output


def test_overlap_mix_class_without_candidates_is_an_error(tmp_path):
    """Views within +-30 deg yaw, +-10 deg pitch: no pair is more than 90 deg apart, so no 'none' class."""
    d = make_views_dir(tmp_path, street(n=3, scenes=1), views_per_pano=12, yaw_max=30.0, pitch_max=10.0)
    res = pair_cli(d, "--overlap-mix", "balanced", "--workers", 1)
    assert res.exit_code == 2, res.output
    assert "--overlap-mix balanced: no same-panorama candidate pair is in the 'none' class" in res.output
    assert len(res.output.strip().splitlines()) == 1 and _no_pair_output(d)
    res = pair_cli(d, "--overlap-mix", "large=1,small=1,none=0", "--workers", 1)
    assert res.exit_code == 0, res.output
    recs = load_pairs(d)
    got = {c: sum(r["overlap"] == c for r in recs) for c in ("large", "small", "none")}
    assert got["large"] == got["small"] > 0 and got["none"] == 0
    # the same for the cross-panorama kind
    d2 = make_views_dir(tmp_path / "x", street(n=3, scenes=1, heading=0.0), views_per_pano=12, yaw_max=30.0,
                        pitch_max=10.0)
    with pytest.raises(DatagenError, match="no cross-panorama candidate pair is in the 'none' class"):
        pair_views(views_table(d2), overlap_mix="large=1,small=1,none=1", pairs_per_pano=0, max_translation=10)


def test_more_pairs_per_pano_than_there_are_is_noted(tmp_path):
    k, P = 5, 3  # 5 views: k(k-1)/2 = 10 distinct pairs per panorama
    d = make_views_dir(tmp_path, street(n=P, scenes=1), views_per_pano=k)
    res = pair_cli(d, "--pairs-per-pano", 100000, "--workers", 1)
    assert res.exit_code == 0, res.output
    recs = load_pairs(d)
    assert len(recs) == P * k * (k - 1) // 2
    assert len({frozenset((r["view1"], r["view2"])) for r in recs}) == len(recs)
    note = (f"--pairs-per-pano 100000: {P} of {P} panorama(s) have fewer distinct view pairs (k views: "
            f"k(k-1)/2 = 10): {P * 10} same-panorama pairs possible of {P * 100000} asked, {P * 10} drawn")
    assert f"note: {note}" in res.output
    assert note in manifest.read_dataset(d)["pair"]["notes"]
    # asking for no more than there are: no such note
    res = pair_cli(d, "--pairs-per-pano", 10, "--workers", 1, "--overwrite")
    assert res.exit_code == 0 and "--pairs-per-pano" not in res.output, res.output
    # cross pairs: the share of each panorama pair is capped at its k*k view pairs
    sel = pair_views(views_table(d), pairs_per_pano=0, max_translation=10, cross_pairs_per_pano=10 ** 6, test_pairs=0)
    n = sel.table.num_rows
    cross = [x for x in sel.notes if x.startswith("--cross-pairs-per-pano")]
    assert len(cross) == 1 and "possible of" in cross[0] and f"{n} drawn" in cross[0]
    assert 0 < n <= 3 * k * k  # street(3): 3 panorama pairs within 10 m


def test_view_whose_bytes_are_not_its_crc32_stops_the_pair_shards(tmp_path, street_dir):
    """views.parquet's crc32 of a view does not describe the bytes at its offset (a hand-edited or
    mismatched views.parquet; the view shards themselves are as rendered, so their sha256 passes):
    the pair-shard writer, which reads every view by offset, stops with one line naming the view."""
    import shutil
    d = tmp_path / "d"
    shutil.copytree(street_dir, d)
    victim = pq.read_table(d / "views.parquet").column("view_id")[5].as_py()
    _rewrite_views(d, lambda r: r.update(crc32=(r["crc32"] + 1) % 2**32) if r["view_id"] == victim else None)
    res = pair_cli(d, "--workers", 1, "--pairs-per-pano", 8, "--test-pairs", 10, "--shard-size", 20)
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and f"view {victim} at offset" in lines[0] and "crc32" in lines[0], res.output
    assert "rerun datagen render" in lines[0]
