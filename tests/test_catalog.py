"""Catalogs: folders, CSV/Parquet files, positions (ENU and WGS84), orientation, and their errors."""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from datagen import DatagenError
from datagen.sources.catalog import embedded_dir, load_catalog, pano_key

from conftest import sample_dir  # noqa: F401  (the sample folder, for tests that need real files)

ROOT = Path(__file__).resolve().parents[1]


def write_csv(path: Path, header: list[str], rows: list[list]) -> Path:
    lines = [",".join(header)] + [",".join("" if v is None else str(v) for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def images(tmp_path) -> Path:
    d = tmp_path / "imgs"
    d.mkdir()
    for name in ("interior", "city"):
        shutil.copy(embedded_dir() / f"{name}.jpg", d / f"{name}.jpg")
    return d


def test_folder_catalog_sorted_with_scene_defaults(images):
    (images / "notes.txt").write_text("not an image")
    cat = load_catalog(images)
    assert [p.pano_id for p in cat.panoramas] == ["city", "interior"]
    assert [p.scene_id for p in cat.panoramas] == ["city", "interior"]  # scene defaults to the panorama
    assert all(Path(p.path).is_file() for p in cat.panoramas)
    assert all(math.isnan(p.east_m) and p.heading_deg == 0.0 for p in cat.panoramas)
    assert cat.positions is None and cat.kind == "folder"


def test_csv_paths_relative_to_catalog_and_orientation(tmp_path, images):
    sub = tmp_path / "cats"
    sub.mkdir()
    cat_path = write_csv(sub / "c.csv", ["pano_id", "path", "scene_id", "heading_deg", "pano_pitch_deg", "pano_roll_deg"],
                         [["a", "../imgs/city.jpg", "s1", 90, 5, -3], ["b", "../imgs/interior.jpg", "", -270, 0, 0]])
    cat = load_catalog(cat_path)
    a, b = cat.panoramas
    assert Path(a.path) == (images / "city.jpg").resolve()
    assert (a.scene_id, a.heading_deg, a.pano_pitch_deg, a.pano_roll_deg) == ("s1", 90.0, 5.0, -3.0)
    assert (b.scene_id, b.heading_deg) == ("b", -270.0)


def test_parquet_catalog_matches_csv(tmp_path, images):
    rows = {"pano_id": ["p1", "p2"], "path": ["imgs/city.jpg", "imgs/interior.jpg"],
            "x_m": [0.0, 3.5], "y_m": [1.0, -2.0], "z_m": [0.0, 0.25]}
    pq.write_table(pa.table(rows), tmp_path / "c.parquet")
    write_csv(tmp_path / "c.csv", list(rows), [list(r) for r in zip(*rows.values())])
    a, b = load_catalog(tmp_path / "c.parquet"), load_catalog(tmp_path / "c.csv")
    assert [p.record() for p in a.panoramas] == [p.record() for p in b.panoramas]
    assert a.positions == "enu"
    assert (a.panoramas[1].east_m, a.panoramas[1].north_m, a.panoramas[1].up_m) == (3.5, -2.0, 0.25)


def test_samples_catalog_is_the_embedded_default():
    emb = load_catalog(None)
    listed = load_catalog(ROOT / "manifests" / "samples.csv")
    assert emb.kind == "embedded" and len(emb.panoramas) >= 2
    assert [(p.pano_id, p.scene_id) for p in listed.panoramas] == [(p.pano_id, p.scene_id) for p in emb.panoramas]
    for a, b in zip(listed.panoramas, emb.panoramas):
        assert Path(a.path).read_bytes() == Path(b.path).read_bytes()


def _ecef(lat, lon, alt):
    """WGS84 geodetic -> ECEF, written out here independently of datagen.geometry."""
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    la, lo = math.radians(lat), math.radians(lon)
    n = a / math.sqrt(1 - e2 * math.sin(la) ** 2)
    return np.array([(n + alt) * math.cos(la) * math.cos(lo), (n + alt) * math.cos(la) * math.sin(lo),
                     (n * (1 - e2) + alt) * math.sin(la)])


def test_wgs84_to_enu_distances_within_a_centimetre(tmp_path, images):
    rng = np.random.default_rng(7)
    lat0, lon0 = 47.3769, 8.5417
    # points up to ~700 m from the centre in each axis: pairwise distances up to ~1 km
    lat = lat0 + rng.uniform(-0.0045, 0.0045, 12)
    lon = lon0 + rng.uniform(-0.0066, 0.0066, 12)
    alt = 400 + rng.uniform(-30, 30, 12)
    rows = [[f"p{i}", "imgs/city.jpg", f"{lat[i]:.10f}", f"{lon[i]:.10f}", f"{alt[i]:.4f}"] for i in range(12)]
    cat = load_catalog(write_csv(tmp_path / "geo.csv", ["pano_id", "path", "lat", "lon", "alt_m"], rows))
    assert cat.positions == "wgs84"
    assert abs(cat.origin["lat"] - lat.mean()) < 1e-9 and abs(cat.origin["lon"] - lon.mean()) < 1e-9
    enu = np.array([[p.east_m, p.north_m, p.up_m] for p in cat.panoramas])
    ecef = np.array([_ecef(float(r[2]), float(r[3]), float(r[4])) for r in rows])
    d_enu = np.linalg.norm(enu[:, None] - enu[None], axis=-1)
    d_ecef = np.linalg.norm(ecef[:, None] - ecef[None], axis=-1)
    assert d_ecef.max() > 900
    assert np.abs(d_enu - d_ecef).max() < 0.01
    # axes: east grows with longitude, north with latitude, up with altitude (flat-earth check, < 0.2 m at 1 km)
    e2, s2 = 0.00669437999014, math.sin(math.radians(cat.origin["lat"])) ** 2
    r_n = 6378137.0 / math.sqrt(1 - e2 * s2)                   # prime vertical radius
    r_m = 6378137.0 * (1 - e2) / (1 - e2 * s2) ** 1.5          # meridian radius
    east_flat = np.radians(lon - cat.origin["lon"]) * (r_n + 400) * math.cos(math.radians(cat.origin["lat"]))
    north_flat = np.radians(lat - cat.origin["lat"]) * (r_m + 400)
    assert np.abs(enu[:, 0] - east_flat).max() < 0.5
    assert np.abs(enu[:, 1] - north_flat).max() < 0.5
    assert np.abs(enu[:, 2] - (alt - cat.origin["alt_m"])).max() < 0.2  # curvature drop ~ d^2 / 2R


def test_pano_key_is_key_safe():
    assert pano_key("scene 1/room.a") == "scene-1-room-a"
    assert "." not in pano_key("a.b.c")


@pytest.mark.parametrize("header,rows,needle", [
    (["pano_id"], [["a"]], "missing column(s) path"),
    (["path"], [["x.jpg"]], "missing column(s) pano_id"),
    (["pano_id", "path"], [["a", "imgs/city.jpg"], ["a", "imgs/interior.jpg"]], "duplicate pano_id 'a'"),
    (["pano_id", "path"], [["a.b", "imgs/city.jpg"], ["a-b", "imgs/interior.jpg"]], "key-safe"),
    (["pano_id", "path"], [], "no rows"),
    (["pano_id", "path", "x_m", "y_m"], [["a", "imgs/city.jpg", 1.0, "nan"]], "position y_m"),
    (["pano_id", "path", "x_m", "y_m"], [["a", "imgs/city.jpg", 1.0, ""]], "position y_m"),
    (["pano_id", "path", "x_m"], [["a", "imgs/city.jpg", 1.0]], "not both x_m and y_m"),
    (["pano_id", "path", "lat", "lon", "x_m", "y_m"], [["a", "imgs/city.jpg", 1, 2, 3, 4]], "both"),
    (["pano_id", "path", "heading_deg"], [["a", "imgs/city.jpg", 361]], "heading_deg 361 is outside"),
    (["pano_id", "path", "heading_deg"], [["a", "imgs/city.jpg", "east"]], "is not a number"),
    (["pano_id", "path", "lat", "lon"], [["a", "imgs/city.jpg", 91, 0]], "lat 91"),
])
def test_bad_catalogs_give_one_line_errors_naming_the_file(tmp_path, images, header, rows, needle):
    path = write_csv(tmp_path / "bad.csv", header, rows)
    with pytest.raises(DatagenError) as e:
        load_catalog(path)
    msg = str(e.value)
    assert needle in msg and str(path) in msg and "\n" not in msg


def test_empty_folder_and_unknown_source(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatagenError, match="no panorama images"):
        load_catalog(tmp_path / "empty")
    with pytest.raises(DatagenError, match="does not exist"):
        load_catalog(tmp_path / "nope")
    (tmp_path / "x.txt").write_text("")
    with pytest.raises(DatagenError, match="not a folder of panoramas or a catalog"):
        load_catalog(tmp_path / "x.txt")


def test_fingerprint_follows_content_not_location(tmp_path, images):
    write_csv(tmp_path / "a.csv", ["pano_id", "path"], [["a", "imgs/city.jpg"]])
    moved = tmp_path / "moved"
    shutil.copytree(images, moved / "imgs")
    write_csv(moved / "a.csv", ["pano_id", "path"], [["a", "imgs/city.jpg"]])
    write_csv(tmp_path / "b.csv", ["pano_id", "path", "heading_deg"], [["a", "imgs/city.jpg", 10]])
    fa, fm, fb = (load_catalog(p).fingerprint() for p in (tmp_path / "a.csv", moved / "a.csv", tmp_path / "b.csv"))
    assert fa == fm and fa != fb


# ---- issue 9: no silent wrong data from a catalog (items 4, 8, 10, 14) ----

CITY, INTERIOR = (str(sample_dir() / f"{n}.jpg") for n in ("city", "interior"))


@pytest.mark.parametrize("text,needle", [
    # a NaN scene_id column (pandas writes 'nan'/'NaN' for a float column of missing values)
    ("pano_id,path,scene_id\na,{c},nan\nb,{i},nan\n", "line 2 (pano 'a'): scene_id 'nan' reads as a missing value"),
    ("pano_id,path,scene_id\na,{c},s1\nb,{i},NaN\n", "line 3 (pano 'b'): scene_id 'NaN' reads as a missing value"),
    ("pano_id,path,scene_id\na,{c},null\n", "scene_id 'null' reads as a missing value"),
    ("pano_id,path\nNaN,{c}\n", "line 2: pano_id 'NaN' reads as a missing value"),
    # csv.DictReader keeps the last of two same-named columns
    ("pano_id,path,path\na,{c},{i}\n", "line 1: column 'path' appears more than once"),
    ("pano_id, path ,scene_id,path\na,{c},s,{i}\n", "line 1: column 'path' appears more than once"),
    ("pano_id,path\na,{c},extra\n", "line 2: 3 values for 2 header columns"),
    # float() alone takes '1_000' and Python booleans
    ("pano_id,path,x_m,y_m\na,{c},1_000,0\n", "line 2 (pano 'a'): x_m '1_000' is not a number"),
    ("pano_id,path,heading_deg\na,{c},1\n\nb,{i},True\n", "line 4 (pano 'b'): heading_deg 'True' is not a number"),
    ("pano_id,path,pano_pitch_deg\na,{c},0x10\n", "pano_pitch_deg '0x10' is not a number"),
    # item 4: latitude / longitude ranges
    ("pano_id,path,lat,lon\na,{c},10,20\nb,{i},-90.5,20\n", "line 3 (pano 'b'): position lat -90.5 is outside [-90, 90]"),
    ("pano_id,path,lat,lon\na,{c},10,180.5\n", "line 2 (pano 'a'): position lon 180.5 is outside [-180, 180]"),
    ("pano_id,path,lat,lon\na,{c},10,-200\n", "position lon -200 is outside [-180, 180]"),
    ("pano_id,path,lat,lon\na,{c},10,inf\n", "line 2 (pano 'a'): position lon 'inf' is not finite"),
    ("pano_id,path,lat,lon\na,{c},nan,1\n", "position lat 'nan' is not finite"),
    # item 14: positions beyond any plausible range
    ("pano_id,path,x_m,y_m\na,{c},0,0\nb,{i},1e308,0\n", "line 3 (pano 'b'): position x_m 1e+308 is outside [-1e+07, 1e+07]"),
    ("pano_id,path,x_m,y_m,z_m\na,{c},0,-1.5e7,0\n", "position y_m -1.5e+07 is outside"),
    ("pano_id,path,x_m,y_m,z_m\na,{c},0,0,2e7\n", "position z_m 2e+07 is outside"),
    ("pano_id,path,x_m,y_m\na,{c},-inf,0\n", "position x_m '-inf' is not finite"),
    ("pano_id,path,lat,lon,alt_m\na,{c},1,2,2e5\n", "position alt_m 200000 is outside [-10000, 100000]"),
    ("pano_id,path,lat,lon,alt_m\na,{c},1,2,-2e4\n", "position alt_m -20000 is outside"),
    ("pano_id,path,heading_deg\na,{c},inf\n", "heading_deg inf is outside [-360, 360]"),
    ("pano_id,path,pano_roll_deg\na,{c},nan\n", "pano_roll_deg 'nan' is empty or NaN"),
])
def test_csv_catalog_errors_name_line_column_and_value(tmp_path, text, needle):
    path = tmp_path / "bad.csv"
    path.write_text(text.format(c=CITY, i=INTERIOR))
    with pytest.raises(DatagenError) as e:
        load_catalog(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and needle in msg and "\n" not in msg, msg


@pytest.mark.parametrize("columns,needle", [
    ({"scene_id": [math.nan, math.nan]}, "row 1 (pano 'a'): scene_id nan is a float, not text"),
    ({"scene_id": [1.0, 2.0]}, "row 1 (pano 'a'): scene_id 1.0 is a float, not text"),
    ({"scene_id": [True, False]}, "scene_id True is a bool, not text"),
    ({"scene_id": ["s", "nan"]}, "row 2 (pano 'b'): scene_id 'nan' reads as a missing value"),
    ({"heading_deg": [0.0, None]}, "row 2 (pano 'b'): heading_deg None is empty or NaN"),
    ({"heading_deg": [False, True]}, "row 1 (pano 'a'): heading_deg False is a bool, not a number"),
    ({"x_m": [True, True], "y_m": [0.0, 0.0]}, "x_m True is a bool, not a number"),
    ({"x_m": ["1_000", "0"], "y_m": [0.0, 0.0]}, "x_m '1_000' is not a number"),
    ({"x_m": [0.0, 1e308], "y_m": [0.0, 0.0]}, "row 2 (pano 'b'): position x_m 1e+308 is outside"),
    ({"lat": [0.0, 0.0], "lon": [0.0, 190.0]}, "row 2 (pano 'b'): position lon 190 is outside [-180, 180]"),
    ({"lat": [95.0, 0.0], "lon": [0.0, 0.0]}, "row 1 (pano 'a'): position lat 95 is outside [-90, 90]"),
    ({"pano_id": pa.array(["a", None], pa.string())}, "row 2: empty pano_id"),
    ({"pano_id": ["a", "  "]}, "row 2: empty pano_id"),
    ({"pano_id": ["a", "a"]}, "duplicate pano_id 'a' (rows 1 and 2)"),
    ({"pano_id": [1.0, 2.0]}, "row 1: pano_id 1.0 is a float, not text"),
    ({"path": pa.array([CITY, None], pa.string())}, "row 2: empty path for pano 'b'"),
    ({"path": [CITY, ""]}, "row 2: empty path for pano 'b'"),
])
def test_parquet_catalog_errors_name_row_column_and_value(tmp_path, columns, needle):
    cols = {"pano_id": ["a", "b"], "path": [CITY, INTERIOR], **columns}
    path = tmp_path / "bad.parquet"
    pq.write_table(pa.table(cols), path)
    with pytest.raises(DatagenError) as e:
        load_catalog(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and needle in msg and "\n" not in msg, msg


def test_parquet_duplicated_column_is_an_error(tmp_path):
    path = tmp_path / "dup.parquet"
    table = pa.Table.from_arrays([pa.array(["a"]), pa.array([CITY]), pa.array([INTERIOR])],
                                 names=["pano_id", "path", "path"])
    pq.write_table(table, path)
    with pytest.raises(DatagenError) as e:
        load_catalog(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and "column 'path' appears more than once" in msg and "\n" not in msg


def test_valid_edge_values_are_accepted(tmp_path):
    # plain decimal spellings, whitespace, range ends inclusive; integer Parquet ids read as written
    path = tmp_path / "ok.csv"
    path.write_text(f"pano_id,path,scene_id,lat,lon,alt_m,heading_deg\n"
                    f"a,{CITY},,90, -180 ,-1e4,-.5\nb,{INTERIOR},s,-90,180,1E5,+360\n")
    a, b = load_catalog(path).panoramas
    assert (a.scene_id, a.heading_deg, b.scene_id, b.heading_deg) == ("a", -0.5, "s", 360.0)
    enu = tmp_path / "enu.parquet"
    pq.write_table(pa.table({"pano_id": [7, 8], "path": [CITY, INTERIOR], "scene_id": pa.array([3, None]),
                             "x_m": [1e7, -1e7], "y_m": [0, 2], "z_m": [-1e7, 0.5]}), enu)
    c, d = load_catalog(enu).panoramas
    assert (c.pano_id, c.scene_id, d.pano_id, d.scene_id) == ("7", "3", "8", "8")
    assert (c.east_m, c.north_m, c.up_m, d.east_m, d.north_m, d.up_m) == (1e7, 0.0, -1e7, -1e7, 2.0, 0.5)


def test_row_order_does_not_move_the_enu_origin(tmp_path):
    rng = np.random.default_rng(3)
    n = 41
    lat = 47.3769 + rng.uniform(-0.01, 0.01, n)
    lon = 179.995 + rng.uniform(-0.01, 0.01, n)          # across the antimeridian, too
    lon = np.where(lon > 180, lon - 360, lon)
    alt = 400 + rng.uniform(-50, 50, n)
    rows = [[f"p{k:02d}", CITY, *(repr(float(v[k])) for v in (lat, lon, alt))] for k in range(n)]
    header = ["pano_id", "path", "lat", "lon", "alt_m"]
    base = load_catalog(write_csv(tmp_path / "c.csv", header, rows))
    ref = {p.pano_id: (p.east_m, p.north_m, p.up_m) for p in base.panoramas}
    naive_sums = {sum(lat)}
    for t in range(10):
        order = rng.permutation(n)
        naive_sums.add(sum(lat[order]))
        cat = load_catalog(write_csv(tmp_path / f"s{t}.csv", header, [rows[k] for k in order]))
        assert cat.origin == base.origin
        assert {p.pano_id: (p.east_m, p.north_m, p.up_m) for p in cat.panoramas} == ref   # bit-identical
        # the fingerprint is over the rows in catalog order (the order defines the shards), so a
        # reordered file is a different dataset; the same rows in the same order fingerprint the same
        by_id = lambda c: type(c)(sorted(c.panoramas, key=lambda p: p.pano_id), c.source, c.kind)
        assert by_id(cat).fingerprint() == by_id(base).fingerprint()
    assert len(naive_sums) > 1  # the data is order-sensitive under plain summation: the test has teeth
    assert abs(base.origin["lon"]) > 179.9 and abs(base.origin["lat"] - 47.3769) < 0.01


@pytest.mark.parametrize("name,text", [
    ("nan_scene.csv", "pano_id,path,scene_id\na,{c},nan\nb,{i},nan\n"),
    ("dup_header.csv", "pano_id,path,path\na,{c},{i}\n"),
    ("far.csv", "pano_id,path,x_m,y_m\na,{c},1e308,0\nb,{i},0,0\n"),
    ("lon.csv", "pano_id,path,lat,lon\na,{c},0,190\n"),
])
def test_cli_render_refuses_bad_catalog_in_one_line(tmp_path, name, text):
    from typer.testing import CliRunner
    from datagen.cli import app
    path = tmp_path / name
    path.write_text(text.format(c=CITY, i=INTERIOR))
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["render", "--panoramas", str(path), "--out", str(out),
                                      "--views-per-pano", "2", "--workers", "1"])
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2, result.output
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: line "), result.output
    assert not out.exists() or not any(out.rglob("*"))


def test_cli_render_refuses_parquet_nan_scene(tmp_path):
    from typer.testing import CliRunner
    from datagen.cli import app
    path = tmp_path / "c.parquet"
    pq.write_table(pa.table({"pano_id": ["a", "b"], "path": [CITY, INTERIOR], "scene_id": [math.nan, math.nan]}), path)
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["render", "--panoramas", str(path), "--out", str(out), "--workers", "1"])
    assert result.exit_code == 2 and result.output.strip().count("\n") == 0, result.output
    assert "row 1 (pano 'a'): scene_id nan is a float, not text" in result.output
    assert not out.exists() or not any(out.rglob("*"))
