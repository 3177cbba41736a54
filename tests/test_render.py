"""`datagen render`: determinism, manifests that point at the right bytes, resume, and bad input."""
from __future__ import annotations

import json
import math
import zlib
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from datagen import DatagenError, FORMAT_VERSION
from datagen.shards import manifest
from datagen.cli import app
from datagen.geometry import wrap_deg, world_to_camera
from datagen.sources.panorama import read_panorama
from datagen.views.perspective import PanoramaSampler
from datagen.shards.layout import VIEW_JSON_FIELDS, VIEW_SCHEMA
from datagen.views.render import render_dataset
from datagen.views.samples import draw_views
from datagen.shards.tar import read_shard, sha256_file
from datagen.storage import read_range

from conftest import sample_dir

SMALL = dict(views_per_pano=4, size=64, progress=False)


@pytest.fixture(scope="module")
def panos(tmp_path_factory) -> Path:
    """Three small (256x128) real panoramas: enough for 64-pixel crops, fast to decode."""
    d = tmp_path_factory.mktemp("panos")
    for name in ("interior", "city", "courtyard"):
        img = cv2.imread(str(sample_dir() / f"{name}.jpg"))
        cv2.imwrite(str(d / f"{name}.jpg"), cv2.resize(img, (256, 128), interpolation=cv2.INTER_AREA))
    return d


def files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_worker_count_does_not_change_a_byte(tmp_path, panos):
    a = render_dataset(panos, tmp_path / "w1", workers=1, panos_per_shard=1, **SMALL)
    b = render_dataset(panos, tmp_path / "w2", workers=2, panos_per_shard=1, **SMALL)
    assert a.views == b.views == 12 and a.shards == b.shards == 3
    fa, fb = files(tmp_path / "w1"), files(tmp_path / "w2")
    assert "views.parquet" in fa and "views/views-000002.tar" in fa
    assert fa.keys() == fb.keys()
    for k in fa:
        assert fa[k] == fb[k], k


def test_manifest_points_at_the_jpeg_bytes_and_json_matches(tmp_path, panos):
    out = tmp_path / "o"
    render_dataset(panos, out, workers=1, panos_per_shard=2, **SMALL)
    views = manifest.read_table(out / "views.parquet", kind="views").to_pylist()
    assert [c for c in VIEW_SCHEMA.names] == manifest.read_table(out / "views.parquet").column_names
    assert len({v["view_id"] for v in views}) == 12 and all("." not in v["view_id"] for v in views)
    members = {}
    for shard in sorted((out / "views").glob("*.tar")):
        for key, parts in read_shard(shard):
            members[key] = parts
    assert set(members) == {v["view_id"] for v in views}
    for v in views:
        data = read_range(out / v["shard"], v["offset"], v["size"])
        assert data == members[v["view_id"]]["jpg"]
        assert v["crc32"] == zlib.crc32(data)  # the checksum every reader by offset checks
        assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (64, 64, 3)
        meta = json.loads(members[v["view_id"]]["json"])
        assert list(meta) == VIEW_JSON_FIELDS
        for f in VIEW_JSON_FIELDS:
            if isinstance(v[f], float) and np.isnan(v[f]):
                assert meta[f] is None
            else:
                assert meta[f] == v[f], f
    doc = json.loads((out / "dataset.json").read_text())
    assert doc["format_version"] == FORMAT_VERSION
    for s in doc["render"]["shards"]:
        assert sha256_file(out / s["path"]) == s["sha256"] and (out / s["path"]).stat().st_size == s["size"]
    # rows in shard order, then by position inside the shard
    keyed = [(v["shard"], v["offset"]) for v in views]
    assert keyed == sorted(keyed)


def test_angles_in_range_uniform_and_seeded_per_panorama(tmp_path, panos):
    from scipy.stats import kstest
    yaw, pitch = draw_views(3, "interior", 2000, -10.0, 20.0)
    assert yaw.min() >= -180 and yaw.max() < 180 and pitch.min() >= -10 and pitch.max() <= 20
    assert kstest(yaw, "uniform", args=(-180, 360)).pvalue > 1e-3
    assert kstest(pitch, "uniform", args=(-10, 30)).pvalue > 1e-3
    assert not np.allclose(draw_views(4, "interior", 5, -10, 20)[0], yaw[:5])
    assert not np.allclose(draw_views(3, "city", 5, -10, 20)[0], yaw[:5])
    # a panorama's views do not depend on the other panoramas or their order
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(panos / "interior.jpg", one)
    a = render_dataset(one, tmp_path / "a", seed=3, pitch_min=-10, pitch_max=20, workers=1, **SMALL)
    render_dataset(panos, tmp_path / "b", seed=3, pitch_min=-10, pitch_max=20, workers=1, **SMALL)
    ta = pq.read_table(tmp_path / "a" / "views.parquet").to_pylist()
    tb = [r for r in pq.read_table(tmp_path / "b" / "views.parquet").to_pylist() if r["pano_id"] == "interior"]
    assert a.views == 4 and [r["yaw_deg"] for r in ta] == [r["yaw_deg"] for r in tb]
    assert np.allclose([r["yaw_deg"] for r in ta], draw_views(3, "interior", 4, -10, 20)[0])


def test_heading_tilt_and_positions_are_recorded_and_rendered(tmp_path, panos):
    cat = tmp_path / "cat.csv"
    cat.write_text("pano_id,path,scene_id,lat,lon,alt_m,heading_deg,pano_pitch_deg,pano_roll_deg\n"
                   f"room 1,{panos}/interior.jpg,house,47.0,8.0,400,90,4,-2\n"
                   f"room.2,{panos}/city.jpg,house,47.0001,8.0,400,-30,0,0\n")
    out = tmp_path / "o"
    render_dataset(cat, out, workers=1, quality=90, **SMALL)
    rows = pq.read_table(out / "views.parquet").to_pylist()
    r = rows[0]
    assert r["view_id"] == "room-1_0000" and rows[4]["view_id"] == "room-2_0000"
    assert (r["pano_id"], r["scene_id"], r["heading_deg"], r["pano_pitch_deg"], r["pano_roll_deg"]) == \
        ("room 1", "house", 90.0, 4.0, -2.0)
    for row in rows:
        assert row["world_yaw_deg"] == pytest.approx(float(wrap_deg(row["heading_deg"] + row["yaw_deg"])))
        rot = world_to_camera(row["world_yaw_deg"], row["pitch_deg"], 0.0).ravel()
        assert np.allclose(row["rotation"], rot, atol=1e-12)
    # the two panoramas are ~11 m apart along north, around the centroid
    assert rows[4]["north_m"] - r["north_m"] == pytest.approx(11.12, abs=0.05)
    assert abs(r["north_m"] + rows[4]["north_m"]) < 1e-6 and abs(r["east_m"]) < 1e-6
    doc = json.loads((out / "dataset.json").read_text())["render"]
    assert doc["catalog"]["positions"] == "wgs84"
    assert doc["catalog"]["origin"]["lat"] == pytest.approx(47.00005)
    # the crop is exactly what the renderer gives for this pose with the tilt compensated
    equi = read_panorama(panos / "interior.jpg")
    crop = PanoramaSampler(equi, 64, 64, 90.0).render(r["yaw_deg"], r["pitch_deg"], 0.0, heading_deg=90.0,
                                                      pano_pitch_deg=4.0, pano_roll_deg=-2.0)
    ok, jpg = cv2.imencode(".jpg", crop, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert read_range(out / r["shard"], r["offset"], r["size"]) == jpg.tobytes()
    untilted = PanoramaSampler(equi, 64, 64, 90.0).render(r["yaw_deg"], r["pitch_deg"], 0.0)
    assert np.abs(untilted.astype(int) - crop.astype(int)).mean() > 2  # the tilt really was applied


def test_rerun_resumes_completed_units_only(tmp_path, panos):
    out = tmp_path / "o"
    first = render_dataset(panos, out, workers=1, panos_per_shard=1, **SMALL)
    assert first.resumed_units == 0 and first.rendered_units == 3
    before = files(out)
    stamps = {p: p.stat().st_mtime_ns for p in (out / "views").glob("*.tar")}
    again = render_dataset(panos, out, workers=1, panos_per_shard=1, **SMALL)
    assert again.resumed_units == 3 and again.rendered_units == 0 and again.views == 12
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    (out / "views" / "views-000001.tar").unlink()
    with open(out / "views" / "views-000002.tar", "r+b") as f:
        f.truncate(1000)  # a damaged shard is redone too
    third = render_dataset(panos, out, workers=1, panos_per_shard=1, **SMALL)
    assert third.resumed_units == 1 and third.rendered_units == 2
    assert files(out) == before


def test_rerun_after_a_panorama_changed_keeps_no_stale_views(tmp_path, panos):
    """Resume keeps a unit only for the same inputs: the rerun after a panorama was replaced is
    refused naming it, --overwrite renders it again, and the folder ends as a fresh render of the
    new panoramas would."""
    src = tmp_path / "panos"
    shutil.copytree(panos, src)
    out, fresh = tmp_path / "o", tmp_path / "fresh"
    render_dataset(src, out, workers=1, panos_per_shard=1, **SMALL)
    img = cv2.imread(str(src / "city.jpg"))
    cv2.imwrite(str(src / "city.jpg"), img[:, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 80])  # other pixels, other size
    with pytest.raises(DatagenError, match=r"city\.jpg: panorama changed since the last run .*use --overwrite"):
        render_dataset(src, out, workers=1, panos_per_shard=1, **SMALL)
    render_dataset(src, out, workers=1, panos_per_shard=1, overwrite=True, **SMALL)
    render_dataset(src, fresh, workers=1, panos_per_shard=1, **SMALL)
    assert files(out) == files(fresh)


def test_rerun_with_another_datagen_version_renders_again(tmp_path, panos, monkeypatch):
    """Views written by another datagen version are not resumed (its renderer may differ, and a
    folder must not mix the two): every unit is rendered again."""
    out = tmp_path / "o"
    render_dataset(panos, out, workers=1, panos_per_shard=1, **SMALL)
    for name, module in list(sys.modules.items()):  # wherever the version is read (workers=1: in-process)
        if (name == "datagen" or name.startswith("datagen.")) and hasattr(module, "__version__"):
            monkeypatch.setattr(module, "__version__", "0.0.0+other")
    again = render_dataset(panos, out, workers=1, panos_per_shard=1, **SMALL)
    assert again.resumed_units == 0 and again.rendered_units == 3

def test_different_parameters_are_refused_unless_overwrite(tmp_path, panos):
    out = tmp_path / "o"
    render_dataset(panos, out, workers=1, **SMALL)
    with pytest.raises(DatagenError, match=r"dataset.json: output folder holds a different dataset \(size: 64 -> 32"):
        render_dataset(panos, out, workers=1, **{**SMALL, "size": 32})
    s = render_dataset(panos, out, workers=1, overwrite=True, **{**SMALL, "size": 32})
    assert s.rendered_units == 1
    assert set(pq.read_table(out / "views.parquet")["width"].to_pylist()) == {32}


def test_interrupted_run_with_other_parameters_is_refused(tmp_path, panos):
    out = tmp_path / "o"
    render_dataset(panos, out, workers=1, panos_per_shard=1, **SMALL)
    (out / "dataset.json").unlink()  # as if the run stopped before the merge
    with pytest.raises(DatagenError, match="parts/views-000000.parquet: output folder holds a different dataset"):
        render_dataset(panos, out, workers=1, panos_per_shard=1, seed=1, **SMALL)


def test_library_is_silent_without_progress(tmp_path, panos, capsys):
    render_dataset(panos, tmp_path / "o", workers=1, **SMALL)
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""


def test_reader_refuses_another_format_version(tmp_path):
    t = pa.table({"a": [1]})
    p = tmp_path / "views.parquet"
    manifest.write_table(p, t, kind="views")
    assert manifest.read_table(p, kind="views").num_rows == 1
    pq.write_table(t.replace_schema_metadata({b"datagen_format_version": b"999", b"datagen_kind": b"views"}), p)
    with pytest.raises(DatagenError, match="format version 999"):
        manifest.read_table(p, kind="views")
    pq.write_table(t, p)
    with pytest.raises(DatagenError, match="not a datagen manifest"):
        manifest.read_table(p)
    (tmp_path / "dataset.json").write_text(json.dumps({"format_version": 999}))
    with pytest.raises(DatagenError, match="dataset.json: written by format version 999"):
        manifest.read_dataset(tmp_path)


# --- through the command line ---

runner = CliRunner()


def cli(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_cli_embedded_default_needs_no_panoramas(tmp_path):
    out = tmp_path / "o"
    r = cli("render", "--out", out, "--views-per-pano", 2, "--size", 32, "--workers", 1)
    assert r.exit_code == 0, r.output
    assert "rendered 10 views of 5 panoramas" in r.output  # the five the package ships
    t = pq.read_table(out / "views.parquet")
    assert sorted(set(t["pano_id"].to_pylist())) == ["city", "courtyard", "forest", "interior", "studio"]
    assert json.loads((out / "dataset.json").read_text())["render"]["catalog"]["kind"] == "embedded"


def _bad_folder(tmp_path, panos, kind):
    d = tmp_path / "in"
    d.mkdir()
    shutil.copy(panos / "city.jpg", d / "city.jpg")
    bad = d / "zz_bad.jpg"
    if kind == "unreadable":
        bad.write_bytes(b"this is a text file, not an image\n" * 10)
    elif kind == "garbage":
        bad.write_bytes(np.random.default_rng(0).bytes(2000))
    elif kind == "truncated":
        data = (panos / "interior.jpg").read_bytes()
        bad.write_bytes(data[: len(data) // 2])
    elif kind == "not21":
        cv2.imwrite(str(bad), np.zeros((100, 300, 3), np.uint8))
    elif kind == "zeroed":  # a real photograph whose middle is zeros, end marker intact
        data = bytearray((sample_dir() / "city.jpg").read_bytes())
        n = len(data)
        data[n // 3:n // 2] = bytes(n // 2 - n // 3)
        bad.write_bytes(bytes(data))
    elif kind == "tiny":
        cv2.imwrite(str(bad), np.full((1, 2, 3), 128, np.uint8))
    elif kind == "small":  # 32-px crops at fov 90 need 128 px for full detail; a quarter of that is 32
        cv2.imwrite(str(bad), cv2.resize(cv2.imread(str(panos / "interior.jpg")), (30, 15)))
    return d, bad


@pytest.mark.parametrize("kind,needle", [("unreadable", "not a readable image"), ("garbage", "not a readable image"),
                                         ("truncated", "truncated"), ("not21", "not a 2:1"),
                                         ("zeroed", "damaged image data (libjpeg: Corrupt JPEG data"),
                                         ("tiny", "panorama 2x1 is too small"),
                                         ("small", "panorama 30x15 is too small for 32x32 crops at fov 90 "
                                                   "(needs >= 32 px wide, 128 for full detail)")])
def test_cli_bad_image_fails_cleanly_or_is_skipped(tmp_path, panos, kind, needle):
    d, bad = _bad_folder(tmp_path, panos, kind)
    out = tmp_path / "o"
    # one panorama per shard: the good one's shard would be written first without the up-front checks
    # of the header and the end; damaged data in the middle shows only in decoding (one shard then)
    per_shard = 10 if kind == "zeroed" else 1
    r = cli("render", "--panoramas", d, "--out", out, "--views-per-pano", 2, "--size", 32, "--workers", 1,
            "--panos-per-shard", per_shard)
    assert r.exit_code == 2
    assert r.output.startswith("error: ") and r.output.count("\n") == 1
    assert str(bad) in r.output and needle in r.output
    assert not [p for p in out.rglob("*") if p.is_file()]  # nothing under a final name, no temporaries
    r = cli("render", "--panoramas", d, "--out", out, "--views-per-pano", 2, "--size", 32, "--workers", 1,
            "--panos-per-shard", per_shard, "--on-error", "skip")
    assert r.exit_code == 0, r.output
    assert "skipped 1 panorama" in r.output and needle in r.output
    render = json.loads((out / "dataset.json").read_text())["render"]
    assert [s["path"] for s in render["skipped"]] == [str(bad)] and render["views"] == 2
    assert set(pq.read_table(out / "views.parquet")["pano_id"].to_pylist()) == {"city"}
    pano_rows = pq.read_table(out / "panoramas.parquet").to_pylist()
    assert [(p["pano_id"], p["views"], bool(p["skipped"])) for p in pano_rows] == [("city", 2, False), ("zz_bad", 0, True)]


def _catalog(tmp_path, panos, text):
    p = tmp_path / "cat.csv"
    p.write_text(text.format(d=panos))
    return p


@pytest.mark.parametrize("make,args,needle", [
    (lambda t, p: (t / "empty").mkdir() or t / "empty", [], "no panorama images"),
    (lambda t, p: _catalog(t, p, "pano_id,file\na,{d}/city.jpg\n"), [], "missing column(s) path"),
    (lambda t, p: _catalog(t, p, "pano_id,path\na,{d}/city.jpg\na,{d}/interior.jpg\n"), [], "duplicate pano_id 'a'"),
    (lambda t, p: _catalog(t, p, "pano_id,path\na,{d}/nope.jpg\n"), [], "nope.jpg: panorama file does not exist"),
    (lambda t, p: _catalog(t, p, "pano_id,path,x_m,y_m\na,{d}/city.jpg,1,nan\n"), [], "position y_m"),
    (lambda t, p: _catalog(t, p, "pano_id,path,heading_deg\na,{d}/city.jpg,400\n"), [], "heading_deg 400"),
    (lambda t, p: p, ["--fov", 0], "fov 0 is outside (0, 180)"),
    (lambda t, p: p, ["--fov", 180], "fov 180 is outside (0, 180)"),
    (lambda t, p: p, ["--pitch-min", -100], "pitch-min -100 is outside [-90, 90]"),
    (lambda t, p: p, ["--pitch-max", 95], "pitch-max 95 is outside [-90, 90]"),
    (lambda t, p: p, ["--pitch-min", 10, "--pitch-max", 0], "pitch-min is above pitch-max"),
    (lambda t, p: p, ["--views-per-pano", 0], "views-per-pano 0 is outside"),
    (lambda t, p: p, ["--roll", "uniform:10:-10"], "roll 'uniform:10:-10': uniform:a:b needs a <= b"),
    (lambda t, p: p, ["--fov", "choice:60,200"], "reaches 200, outside the pinhole camera's valid field"),
    (lambda t, p: p, ["--lens", "kb", "--lens-param", "k9=1"], "lens parameter 'k9'"),
    (lambda t, p: p, ["--aspect", "0.5"], "aspect 0.5 is outside [1, inf]"),
])
def test_cli_bad_input_one_line_error_exit_2(tmp_path, panos, make, args, needle):
    src = make(tmp_path, panos)
    out = tmp_path / "o"
    r = cli("render", "--panoramas", src, "--out", out, "--size", 32, "--views-per-pano", 2, "--workers", 1, *args)
    assert r.exit_code == 2, r.output
    assert r.output.startswith("error: ") and r.output.count("\n") == 1, r.output
    assert needle in r.output
    if not args:  # input problems name the folder or catalog
        assert str(src.resolve()) in r.output
    assert not out.exists() or not [p for p in out.rglob("*") if p.is_file()]


def test_cli_skip_with_nothing_left_is_an_error(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    (d / "a.jpg").write_bytes(b"not an image")
    out = tmp_path / "o"
    r = cli("render", "--panoramas", d, "--out", out, "--size", 32, "--views-per-pano", 2, "--on-error", "skip")
    assert r.exit_code == 2 and "all 1 panorama(s) were skipped" in r.output and str(d / "a.jpg") in r.output
    assert not (out / "views.parquet").exists() and not (out / "dataset.json").exists()


def test_overwrite_replaces_a_dataset_from_another_version(tmp_path, panos):
    out = tmp_path / "o"
    out.mkdir()
    (out / "dataset.json").write_text(json.dumps({"format_version": 999, "render": {}}))
    with pytest.raises(DatagenError, match="format version 999"):
        render_dataset(panos, out, workers=1, **SMALL)
    render_dataset(panos, out, workers=1, overwrite=True, **SMALL)
    assert manifest.read_dataset(out, required="render")["render"]["views"] == 12


def test_overwrite_removes_pairs_built_on_the_old_views(tmp_path, panos):
    from datagen.pairs.stage import pair_dataset
    out = tmp_path / "out"
    render_dataset(panos, out, workers=1, **SMALL)
    pair_dataset(out, test_pairs=4, shard_size=8, workers=1, progress=False)
    assert (out / "pairs.parquet").exists() and list((out / "pairs").glob("*.tar"))
    render_dataset(panos, out, workers=1, overwrite=True, **{**SMALL, "size": 32})
    assert not (out / "pairs.parquet").exists() and not list((out / "pairs").glob("*.tar"))


def test_cli_allow_small_renders_a_small_panorama_but_never_an_unsamplable_one(tmp_path, panos):
    d, bad = _bad_folder(tmp_path, panos, "small")
    out = tmp_path / "o"
    args = ("render", "--panoramas", d, "--out", out, "--views-per-pano", 2, "--size", 32, "--workers", 1)
    r = cli(*args, "--on-error", "skip")
    assert r.exit_code == 0 and "skipped 1 panorama" in r.output, r.output
    r = cli(*args, "--on-error", "skip", "--allow-small")  # the unit that skipped it is redone
    assert r.exit_code == 0 and "skipped" not in r.output, r.output
    assert set(pq.read_table(out / "views.parquet")["pano_id"].to_pylist()) == {"city", "zz_bad"}
    assert json.loads((out / "dataset.json").read_text())["render"]["params"]["allow_small"] is True
    cv2.imwrite(str(d / "zz_tiny.jpg"), np.full((1, 2, 3), 128, np.uint8))
    r = cli(*args, "--allow-small", "--out", tmp_path / "o2")
    assert r.exit_code == 2 and f"{d / 'zz_tiny.jpg'}: panorama 2x1 is too small to sample" in r.output, r.output


def _same_size_new_pixels(path: Path) -> None:
    """Change a panorama's pixels, keeping its file size: re-encode an uncompressed PNG."""
    img = cv2.imread(str(path))
    img = 255 - img
    before = path.stat().st_size
    cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 0])
    assert path.stat().st_size == before


def _flip_entropy_byte(path: Path) -> None:
    """Change a JPEG's pixels in place (one bit inside its entropy-coded data), size unchanged."""
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x04
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("ext,change", [("png", _same_size_new_pixels), ("jpg", _flip_entropy_byte)])
def test_rerun_after_a_panorama_changed_is_refused_not_resumed(tmp_path, panos, ext, change):
    import hashlib
    d = tmp_path / "in"
    d.mkdir()
    for name in ("city", "interior"):
        cv2.imwrite(str(d / f"{name}.{ext}"), cv2.imread(str(panos / f"{name}.jpg")),
                    [cv2.IMWRITE_PNG_COMPRESSION, 0] if ext == "png" else [])
    out = tmp_path / "o"
    args = ("render", "--panoramas", d, "--out", out, "--views-per-pano", 2, "--size", 32, "--workers", 1,
            "--panos-per-shard", 1)
    assert cli(*args).exit_code == 0
    rows = pq.read_table(out / "panoramas.parquet").to_pylist()
    assert [r["sha256"] for r in rows] == [hashlib.sha256((d / f"{n}.{ext}").read_bytes()).hexdigest()
                                           for n in ("city", "interior")]
    before = files(out)
    size = (d / f"interior.{ext}").stat().st_size
    change(d / f"interior.{ext}")
    assert (d / f"interior.{ext}").stat().st_size == size
    r = cli(*args)
    assert r.exit_code == 2 and r.output.count("\n") == 1, r.output
    assert f"error: {d / f'interior.{ext}'}: panorama changed since the last run" in r.output
    assert "--overwrite" in r.output and "resumed" not in r.output
    assert files(out) == before  # nothing touched
    r = cli(*args, "--overwrite")  # the flipped bit is one libjpeg decodes without a warning (measured)
    assert r.exit_code == 0 and "resumed" not in r.output, r.output
    after = files(out)
    assert after["views/views-000000.tar"] == before["views/views-000000.tar"]  # city: same bytes
    assert after["views/views-000001.tar"] != before["views/views-000001.tar"]  # interior: its new pixels
    assert cli(*args).output.count("resumed: 2 of 2") == 1  # and now resumes


@pytest.mark.parametrize("value", ["", "   ", "\t"])
@pytest.mark.parametrize("option", ["--out", "--panoramas"])
def test_cli_empty_path_is_an_error(tmp_path, panos, monkeypatch, option, value):
    monkeypatch.chdir(tmp_path)
    args = {"--out": tmp_path / "o", "--panoramas": panos, option: value}
    r = cli("render", "--panoramas", args["--panoramas"], "--out", args["--out"], "--size", 32,
            "--views-per-pano", 2, "--workers", 1)
    assert r.exit_code == 2 and r.output.count("\n") == 1, r.output
    assert f"error: {option} {value!r}: an empty path is not allowed" in r.output
    assert list(tmp_path.iterdir()) == []  # nothing in the current folder


@pytest.mark.parametrize("value", ["", " "])
def test_cli_pair_empty_dir_is_an_error(tmp_path, monkeypatch, value):
    monkeypatch.chdir(tmp_path)
    r = cli("pair", value)
    assert r.exit_code == 2
    assert r.output == f"error: DIR {value!r}: an empty path is not allowed (use . for the current folder)\n"


def test_cli_out_in_the_panorama_folder_is_refused(tmp_path, panos):
    d = tmp_path / "in"
    shutil.copytree(panos, d)
    names = sorted(p.name for p in d.iterdir())
    for out in (d, d / "out", d / "a" / "b"):
        r = cli("render", "--panoramas", d, "--out", out, "--size", 32, "--views-per-pano", 2, "--workers", 1)
        assert r.exit_code == 2 and r.output.count("\n") == 1, r.output
        assert f"--out {out}: is {'the' if out == d else 'inside the'} panorama folder {d}" in r.output
        assert sorted(p.name for p in d.iterdir()) == names
    cat = _catalog(tmp_path, d, "pano_id,path\na,{d}/city.jpg\n")  # a catalog: not a folder its images are in
    r = cli("render", "--panoramas", cat, "--out", d, "--size", 32, "--views-per-pano", 2, "--workers", 1)
    assert r.exit_code == 2 and f"--out {d}: is the panorama folder {d}" in r.output
    r = cli("render", "--panoramas", cat, "--out", d / "o", "--size", 32, "--views-per-pano", 2,
            "--workers", 1)
    assert r.exit_code == 0, r.output  # a sub-folder beside a catalog's images is fine


def test_view_json_is_byte_for_byte_json_dumps():
    """The spliced JSON encoder against the plain one (the stdlib json.dumps of the same dict), with
    one camera for every view (its fields constant) and with per-view cameras (spliced too)."""
    from datagen.views.samples import CAMERA_FIELDS, PER_VIEW, ViewJson
    rng = np.random.default_rng(5)
    edge = [0.0, -0.0, 1e-300, -1e300, 5e-324, 0.1, 1 / 3, 179.99999999999997, -180.0, 1e16, 123456789.125]
    for trial in range(40):
        floats = list(rng.uniform(-200, 200, 16) * 10.0 ** rng.integers(-8, 8, 16)) + edge
        pick = lambda: float(floats[rng.integers(len(floats))])  # noqa: E731
        camera = lambda: {"roll_deg": pick(), "fov_deg": pick(), "width": int(rng.integers(8, 9000)),  # noqa: E731
                          "height": int(rng.integers(8, 9000)), "vfov_deg": pick(),
                          "camera_model": ["pinhole", "radial", "kb"][trial % 3], "fx": pick(), "fy": pick(),
                          "cx": pick(), "cy": pick(), "camera_params": [pick() for _ in range(trial % 5)]}
        const = {"pano_id": ["a", "ü-ñ \"q\" \\ /\t", "日本", "x" * 50][trial % 4], "scene_id": f"s{trial}",
                 "heading_deg": pick(), "pano_pitch_deg": pick(),
                 "pano_roll_deg": pick(), "east_m": math.nan if trial % 3 == 0 else pick(),
                 "north_m": math.nan if trial % 3 == 0 else pick(), "up_m": math.nan if trial % 2 else pick()}
        per_camera = trial % 2 == 1
        varying = PER_VIEW + CAMERA_FIELDS if per_camera else PER_VIEW
        if not per_camera:
            const.update(camera())
        enc = ViewJson(const, varying)
        assert enc.varying == tuple(f for f in VIEW_JSON_FIELDS if f in varying)
        for k in range(5):
            view = {"view_id": f"{const['pano_id']}_{k:04d}", "yaw_deg": pick(), "pitch_deg": pick(),
                    "world_yaw_deg": pick(), "rotation": [pick() for _ in range(9)],
                    "gravity": [pick() for _ in range(3)], **(camera() if per_camera else {})}
            d = {f: ({**const, **view}[f]) for f in VIEW_JSON_FIELDS}
            d = {f: (None if isinstance(v, float) and math.isnan(v) else v) for f, v in d.items()}
            want = json.dumps(d, separators=(",", ":"), allow_nan=False).encode()
            assert enc.encode(*(view[f] for f in enc.varying)) == want
    with pytest.raises(ValueError, match="heading_deg"):
        ViewJson({**const, **camera(), "heading_deg": math.nan})  # NaN is null only for a missing position
    with pytest.raises(ValueError, match="gravity"):
        ViewJson({**const, **camera()}).encode("v", 0.0, 0.0, 0.0, [0.0] * 9, [0.0, math.nan, 0.0])


def test_long_panorama_names_render_pair_and_load(tmp_path, panos):
    """Panorama names past tar's 100-byte ustar field (the view members get pax headers): render,
    pair and the loader work; GNU tar and Python's tarfile list the members. A name too long for
    the views' file names is refused before any shard is written."""
    import subprocess
    import tarfile

    from datagen.loader import PairLoader
    from datagen.pairs.stage import pair_dataset

    long = tmp_path / "long"
    long.mkdir()
    names = {}
    for i, p in enumerate(sorted(panos.glob("*.jpg"))):
        name = f"{p.stem}_" + "x" * (110 + 20 * i)
        shutil.copy(p, long / f"{name}.jpg")
        names[name] = p.stem
    out = tmp_path / "o"
    render_dataset(long, out, workers=2, panos_per_shard=1, **SMALL)
    views = manifest.read_table(out / "views.parquet").to_pylist()
    assert {v["pano_id"] for v in views} == set(names) and max(len(v["view_id"]) for v in views) > 150
    for shard in sorted((out / "views").glob("*.tar")):
        with tarfile.open(shard) as tar:
            tf_names = tar.getnames()
        if shutil.which("tar"):
            assert subprocess.run(["tar", "-tf", str(shard)], capture_output=True, text=True,
                                  check=True).stdout.split() == tf_names
        assert {n.rsplit(".", 1)[0] for n in tf_names} == {v["view_id"] for v in views if v["shard"] in str(shard)}
    for v in views:
        assert zlib.crc32(read_range(out / v["shard"], v["offset"], v["size"])) == v["crc32"]
    pair_dataset(out, pairs_per_pano=4, test_pairs=2, test_scenes=next(iter(names)), shard_size=5, workers=1,
                 progress=False)
    ld = PairLoader(out, batch_size=2, image_size=32, num_workers=0, world_size=1, ragged="pad")
    assert sum(len(b["pair_id"]) for b in ld) >= ld.num_samples > 0 and ld.stats["bad_samples"] == 0
    too_long = tmp_path / "too_long"
    too_long.mkdir()
    shutil.copy(next(panos.glob("*.jpg")), too_long / f"{'y' * 250}.jpg")
    res = CliRunner().invoke(app, ["render", "--panoramas", str(too_long), "--out", str(tmp_path / "t"),
                                   "--views-per-pano", "2", "--size", "32"])
    assert res.exit_code == 2 and "is too long to name its views' files (longer than 255 bytes)" in res.output
    assert not list((tmp_path / "t").rglob("*.tar"))


CAMERAS = dict(roll="uniform:-60:60", fov="uniform:50:110", fov_axis="long", aspect="choice:4/3,2", portrait=0.5,
               lens="radial", lens_params=["k1=uniform:-0.15:0.1"])


def test_per_view_cameras_do_not_depend_on_the_worker_count(tmp_path, panos):
    a = render_dataset(panos, tmp_path / "w1", workers=1, panos_per_shard=1, **SMALL, **CAMERAS)
    b = render_dataset(panos, tmp_path / "w2", workers=2, panos_per_shard=1, **SMALL, **CAMERAS)
    assert a.views == b.views == 12
    fa, fb = files(tmp_path / "w1"), files(tmp_path / "w2")
    assert fa.keys() == fb.keys() and all(fa[k] == fb[k] for k in fa)
    # and a panorama's views do not depend on the others
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(panos / "city.jpg", alone / "city.jpg")
    render_dataset(alone, tmp_path / "one", workers=1, **SMALL, **CAMERAS)
    one = {r["view_id"]: r for r in manifest.read_table(tmp_path / "one" / "views.parquet").to_pylist()}
    for r in manifest.read_table(tmp_path / "w1" / "views.parquet").to_pylist():
        if r["pano_id"] == "city":
            keep = [k for k in r if k not in ("shard", "offset", "east_m", "north_m", "up_m")]  # (NaN != NaN)
            assert [r[k] for k in keep] == [one[r["view_id"]][k] for k in keep]


def test_per_view_cameras_are_recorded_as_rendered(tmp_path, panos):
    """Each JPEG has its row's size; the JSON member is the row; the row's camera is the drawn one
    (sizes, long-side fov, roll, lens parameter in range) and its gravity the rotation's middle column."""
    from datagen.cameras import camera_from_dict
    out = tmp_path / "o"
    render_dataset(panos, out, workers=1, **{**SMALL, "views_per_pano": 12}, **CAMERAS)
    rows = manifest.read_table(out / "views.parquet", kind="views").to_pylist()
    members = {k: p for shard in sorted((out / "views").glob("*.tar")) for k, p in read_shard(shard)}
    sizes = set()
    for r in rows:
        img = cv2.imdecode(np.frombuffer(members[r["view_id"]]["jpg"], np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (r["height"], r["width"], 3)
        meta = json.loads(members[r["view_id"]]["json"])
        assert list(meta) == VIEW_JSON_FIELDS and all(meta[f] == r[f] or (meta[f] is None and math.isnan(r[f]))
                                                      for f in VIEW_JSON_FIELDS)
        cam = camera_from_dict(r)
        sizes.add((cam.width, cam.height))
        long_fov = r["fov_deg"] if cam.width >= cam.height else r["vfov_deg"]
        assert 50 <= long_fov < 110 and -60 <= r["roll_deg"] < 60 and -0.15 <= cam.params[0] < 0.1
        assert cam.hfov_deg == pytest.approx(r["fov_deg"], abs=1e-9) and cam.vfov_deg == pytest.approx(r["vfov_deg"], abs=1e-9)
        rot = np.reshape(r["rotation"], (3, 3))
        assert np.allclose(rot, world_to_camera(r["world_yaw_deg"], r["pitch_deg"], r["roll_deg"]), atol=1e-15)
        assert np.array_equal(r["gravity"], rot[:, 1])
    assert sizes == {(64, 48), (48, 64), (64, 32), (32, 64)}
    doc = json.loads((out / "dataset.json").read_text())["render"]["params"]
    assert (doc["roll"], doc["aspect"], doc["lens"], doc["lens_params"]) == (
        "uniform:-60:60", "choice:1.3333333333333333,2", "radial", {"k1": "uniform:-0.15:0.1"})
    # another distribution is another dataset: refused without --overwrite
    with pytest.raises(DatagenError, match="roll: 'uniform:-60:60' -> 'uniform:-60:61'"):
        render_dataset(panos, out, workers=1, **{**SMALL, "views_per_pano": 12}, **{**CAMERAS, "roll": "uniform:-60:61"})


def test_lens_fit_fill_and_shrink(tmp_path, panos):
    """A barrel lens whose corners pass its fold: 'fill' leaves them black, 'shrink' narrows the view."""
    kw = dict(fov=100.0, fov_kind="focal", lens="radial", lens_params=["k1=-0.3"])
    for fit, black in (("fill", True), ("shrink", False)):
        out = tmp_path / fit
        render_dataset(panos, out, workers=1, lens_fit=fit, quality=100, **SMALL, **kw)
        for shard in sorted((out / "views").glob("*.tar")):
            for _, parts in read_shard(shard):
                img = cv2.imdecode(np.frombuffer(parts["jpg"], np.uint8), cv2.IMREAD_COLOR)
                corners = img[[0, 0, -1, -1], [0, -1, 0, -1]].astype(int)
                assert (corners.max() <= 8) == black, (fit, corners)
        rows = manifest.read_table(out / "views.parquet").to_pylist()
        f = 32 / math.tan(math.radians(50))
        assert all((r["fx"] > f * 1.01) == (fit == "shrink") for r in rows)


def _marker_directions():
    lon, lat = np.meshgrid(np.arange(-180.0, 180.0, 30.0) + 7.0, [-40.0, -10.0, 20.0, 50.0])
    return lon.ravel(), lat.ravel()


def _markers_panorama(width: int = 1024) -> np.ndarray:
    """Black, with small round spots (1.2 px sigma on the sphere) at _marker_directions."""
    import reference_renderer as ref
    lon = (np.arange(width) + 0.5) / width * 360.0 - 180.0
    lat = 90.0 - (np.arange(width // 2) + 0.5) / (width // 2) * 180.0
    d = ref.direction(*np.meshgrid(lon, lat))
    img = np.zeros(d.shape[:2])
    sigma = 1.2 * 2 * np.pi / width
    for lo, la in zip(*_marker_directions()):
        ang = np.arccos(np.clip(d @ ref.direction(lo, la), -1, 1))
        img = np.maximum(img, np.exp(-(ang ** 2) / (2 * sigma ** 2)))
    img = np.round(255 * img).astype(np.uint8)
    return np.dstack([img, img, img])


def test_labels_say_where_the_content_is(tmp_path):
    """End to end, through the stored labels only: each marker the row's camera (views.parquet: model,
    fx, fy, cx, cy, parameters, size) and rotation put inside a view, projected by the reference lens
    (tests/reference_renderer.py), is where the JPEG shows it. Measured: within 0.13 px over 24
    views' 98 markers (radial lenses, roll, portrait and landscape); bound 0.3 px. A flipped roll,
    swapped focal lengths or width and height, or a negated k1 in the labels moves them by pixels."""
    import reference_renderer as ref
    from datagen.cameras import camera_from_dict
    panos = tmp_path / "panos"
    panos.mkdir()
    cv2.imwrite(str(panos / "markers.png"), _markers_panorama())
    out = tmp_path / "o"
    render_dataset(panos, out, workers=1, views_per_pano=24, size=128, quality=100, progress=False,
                   roll="uniform:-90:90", fov="uniform:60:100", fov_axis="long", aspect="choice:4/3,2",
                   portrait=0.5, lens="radial", lens_params=["k1=uniform:-0.15:0.15"], pitch="uniform:-40:40")
    members = {k: p for shard in sorted((out / "views").glob("*.tar")) for k, p in read_shard(shard)}
    dirs = ref.direction(*_marker_directions())
    worst, seen, views = 0.0, 0, 0
    for r in manifest.read_table(out / "views.parquet", kind="views").to_pylist():
        cam = camera_from_dict(r)
        lens = ref.Lens(r["camera_model"], r["camera_params"], f=r["fx"], fy=r["fy"], width=r["width"],
                        height=r["height"])
        lens.px, lens.py = r["cx"] + 0.5, r["cy"] + 0.5  # the manifest's index convention -> continuous
        img = cv2.imdecode(np.frombuffer(members[r["view_id"]]["jpg"], np.uint8), cv2.IMREAD_GRAYSCALE).astype(float)
        d = dirs @ np.reshape(r["rotation"], (3, 3)).T
        u, v, ok = lens.project(d)
        u, v = u - 0.5, v - 0.5
        inside = ok & (d[:, 2] > 0) & (u > 6) & (v > 6) & (u < cam.width - 7) & (v < cam.height - 7)
        close = np.hypot(u[:, None] - u[None], v[:, None] - v[None]) + np.eye(len(u)) * 1e9
        views += bool(inside.any())
        for i in np.flatnonzero(inside & (close.min(axis=1) > 14)):
            y0, x0 = int(round(v[i])), int(round(u[i]))
            win = img[y0 - 5:y0 + 6, x0 - 5:x0 + 6]
            assert win.sum() > 200, (r["view_id"], u[i], v[i])  # a marker is there at all
            ys, xs = np.mgrid[y0 - 5:y0 + 6, x0 - 5:x0 + 6]
            got = ((win * xs).sum() / win.sum(), (win * ys).sum() / win.sum())
            worst = max(worst, math.hypot(got[0] - u[i], got[1] - v[i]))
            seen += 1
    assert seen >= 40 and views >= 15, (seen, views)
    assert worst < 0.3, worst
