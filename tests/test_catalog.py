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
