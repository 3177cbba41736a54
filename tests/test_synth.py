"""The procedural world: renders agree with the pipeline's crops, and translated-pair labels are exact.

Every image check renders a pinhole view straight from the 3D scene and compares it with a crop
the pipeline cut from a panorama; a deliberately wrong pose must score far worse, so a sign or
frame error cannot pass.
"""
import csv
import json

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from datagen import DatagenError
from datagen import geometry as g
from datagen.sources import synth
from datagen.sources.synth import raycast, shade, stage

CROP = 128


def psnr(a, b) -> float:
    mse = np.mean((np.asarray(a, float) - np.asarray(b, float)) ** 2)
    return float(10 * np.log10(255.0 ** 2 / max(mse, 1e-12)))


def jpeg_roundtrip(img):
    return cv2.imdecode(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1], cv2.IMREAD_COLOR)


def crop_by_geometry(pano, yaw, pitch, heading):
    """Reference crop straight from geometry.py (independent of datagen.views.perspective)."""
    h, w = pano.shape[:2]
    d = g.camera_rays(CROP, CROP, 90.0) @ g.camera_to_panorama(yaw, pitch, 0.0, heading).T
    u, v = g.lonlat_to_pixel(*g.direction_to_lonlat(d), w, h)
    return cv2.remap(pano, (u % w).astype(np.float32), v.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_WRAP)


@pytest.fixture(scope="module", params=["street", "room"])
def world(request):
    scene = synth.make_scene(request.param, 5, length_m=30)
    pos, heading = np.array([0.3, 2.0, 1.6]), 37.0
    pano = jpeg_roundtrip(synth.render_equirect(scene, pos, heading, 512, 256))
    return scene, pos, heading, pano


POSES = [(49.0, -21.0), (-165.0, -40.0), (113.0, 37.0), (-20.0, 12.0)]


def _wrong_poses(heading, yaw, pitch):
    # sign errors of yaw, heading and pitch, and a 3-degree yaw offset
    return [(heading - yaw, pitch), (-heading + yaw, pitch), (heading + yaw, -pitch), (heading + yaw + 3, pitch)]


@pytest.mark.parametrize("cutter", ["geometry", "PanoramaSampler"])
def test_pinhole_render_matches_crop_of_panorama(world, cutter):
    scene, pos, heading, pano = world
    if cutter == "PanoramaSampler":
        from datagen.views import PanoramaSampler
        sampler = PanoramaSampler(pano, CROP, CROP, 90.0)
        cut = lambda yaw, pitch: sampler.render(yaw, pitch, 0.0, heading_deg=heading)  # noqa: E731
    else:
        cut = lambda yaw, pitch: crop_by_geometry(pano, yaw, pitch, heading)  # noqa: E731
    for yaw, pitch in POSES:
        crop = cut(yaw, pitch)
        direct = synth.render_pinhole(scene, pos, g.camera_to_world(heading + yaw, pitch), CROP, CROP, 90.0)
        good = psnr(crop, direct)
        assert good >= 27.0, (yaw, pitch, good)
        for wy, wp in _wrong_poses(heading, yaw, pitch):
            bad = psnr(crop, synth.render_pinhole(scene, pos, g.camera_to_world(wy, wp), CROP, CROP, 90.0))
            assert bad < good - 4.0, ((yaw, pitch), (wy, wp), good, bad)


def test_panorama_centre_column_faces_heading():
    # the centre column of a panorama with heading h is what a camera with world yaw h sees
    scene = synth.make_scene("street", 2, length_m=20)
    pos = np.array([-0.2, 1.0, 1.7])
    a = synth.render_equirect(scene, pos, 0.0, 256, 128)
    b = synth.render_equirect(scene, pos, 90.0, 256, 128)
    # heading 90 shifts content left by a quarter turn: column c of b is column c + W/4 of a
    assert psnr(np.roll(a, -64, axis=1), b) > 40
    assert psnr(np.roll(a, 64, axis=1), b) < 25


def test_culling_is_exact(monkeypatch):
    scene = synth.make_scene("street", 1, length_m=20)
    pos = np.array([0.1, -3.0, 1.7])
    fast = synth.render_equirect(scene, pos, 20.0, 128, 64)
    monkeypatch.setattr(raycast, "bundle_candidates", lambda bundles, n, c, r: np.arange(n))
    np.testing.assert_array_equal(fast, synth.render_equirect(scene, pos, 20.0, 128, 64))


def test_lamp_culling_is_exact(monkeypatch):
    # a long hall has lamps beyond the cull radius on both sides of the camera; dropping them changes no
    # pixel, also in narrow views down the hall into the fog (where a radius of 95 m already shows)
    import dataclasses
    scene = synth.make_scene("room", 3, length_m=300)
    pos = np.array([0.4, 100.0, 1.6])
    far = np.linalg.norm(scene.lights - g.enu_to_world(pos), axis=1) >= shade.LAMP_CULL_M
    assert far.sum() > 10 and (~far).sum() > 10

    def views(scene):
        down_hall = [synth.render_pinhole(scene, pos, g.camera_to_world(180.0, p), 96, 96, 20.0) for p in (0.0, 8.0)]
        return [synth.render_equirect(scene, pos, 30.0, 128, 64), *down_hall]
    culled = views(scene)
    with monkeypatch.context() as m:
        m.setattr(shade, "LAMP_CULL_M", np.inf)
        for a, b in zip(culled, views(scene)):
            np.testing.assert_array_equal(a, b)
    # and the lamps do light the hall (so the comparison above had lamps to lose)
    unlit = views(dataclasses.replace(scene, lights=np.zeros((0, 3))))
    assert all(np.mean(np.abs(a.astype(int) - b)) > 15 for a, b in zip(culled, unlit))  # measured 41-70


def test_sift_recovers_rotation_between_two_views():
    # the textures carry enough detail for SIFT: matches between two views from one point fit R_rel
    scene = synth.make_scene("street", 6, length_m=20)
    pos = np.array([0.2, 0.0, 1.7])
    R1, R2 = g.world_to_camera(70.0, 5.0), g.world_to_camera(95.0, -8.0)
    ims = [cv2.cvtColor(synth.render_pinhole(scene, pos, R.T, 256, 256, 90.0), cv2.COLOR_BGR2GRAY)
           for R in (R1, R2)]
    sift = cv2.SIFT_create()
    (k1, d1), (k2, d2) = (sift.detectAndCompute(im, None) for im in ims)
    good = [m for m, n in cv2.BFMatcher().knnMatch(d1, d2, k=2) if m.distance < 0.75 * n.distance]
    assert len(good) >= 40, len(good)
    Kinv = np.linalg.inv(g.intrinsics(256, 256, 90.0))

    def rays(kps, idx):
        uv = np.array([kps[i].pt for i in idx])
        r = np.c_[uv, np.ones(len(uv))] @ Kinv.T
        return r / np.linalg.norm(r, axis=1, keepdims=True)
    a, b = rays(k1, [m.queryIdx for m in good]), rays(k2, [m.trainIdx for m in good])

    def kabsch(a, b):  # R with b ~ R a
        u, _, vt = np.linalg.svd(b.T @ a)
        return u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt

    def errors(R):
        return np.degrees(np.arccos(np.clip(np.sum((a @ R.T) * b, axis=1), -1, 1)))
    rng = np.random.default_rng(0)  # RANSAC: window grids repeat, so some matches are wrong
    best = max((errors(kabsch(a[i], b[i])) < 0.5 for i in (rng.choice(len(a), 2, replace=False)
                                                           for _ in range(300))), key=np.sum)
    assert best.sum() >= 30 and best.mean() > 0.4, (best.sum(), len(a))
    R = kabsch(a[best], b[best])
    assert g.rotation_error_deg(R, g.relative_rotation(R1, R2)) < 0.3


def test_shadows_exist(monkeypatch):
    scene = synth.make_scene("street", 4, length_m=20)
    pano = synth.render_equirect(scene, (0.0, 0.0, 1.7), 0.0, 256, 128)
    # shadow rays matter: with every shadow ray unblocked, parts of the ground get brighter
    trace = shade.trace_boxes

    def no_shadows(scene, idx, o, d, t, obj, axis, any_hit=False):
        return np.zeros(len(d), bool) if any_hit else trace(scene, idx, o, d, t, obj, axis)
    monkeypatch.setattr(shade, "trace_boxes", no_shadows)
    unshadowed = synth.render_equirect(scene, (0.0, 0.0, 1.7), 0.0, 256, 128)
    lower = slice(70, 128)
    diff = unshadowed[lower].astype(int) - pano[lower]
    assert (diff.max(axis=2) > 20).mean() > 0.02  # some of the ground lies in shadow
    assert diff.min() >= -2  # removing shadows never darkens (beyond rounding)


def test_bad_input_is_a_clear_error(tmp_path):
    street, room = synth.make_scene("street", 0, length_m=10), synth.make_scene("room", 0, length_m=10)
    with pytest.raises(DatagenError, match="not above the ground"):
        synth.render_equirect(street, (0.0, 0.0, -1.0), 0.0, 64, 32)
    with pytest.raises(DatagenError, match="outside the room"):
        synth.render_equirect(room, (50.0, 0.0, 1.6), 0.0, 64, 32)
    with pytest.raises(DatagenError, match="unknown scene"):
        synth.make_scene("moon")
    with pytest.raises(DatagenError, match="n-scenes 3 is above n-panos 2"):
        synth.synth_dataset(tmp_path / "x", n_panos=2, n_scenes=3, width=64)
    with pytest.raises(DatagenError, match="width 63 must be even"):
        synth.synth_dataset(tmp_path / "x", n_panos=2, width=63)
    assert not (tmp_path / "x").exists()


def _read_catalog(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_dataset_catalog_positions_headings_and_determinism(tmp_path):
    a = synth.synth_dataset(tmp_path / "a", n_panos=5, spacing_m=3.0, width=128, seed=7, n_scenes=1)
    b = synth.synth_dataset(tmp_path / "b", n_panos=5, spacing_m=3.0, width=128, seed=7, n_scenes=1, workers=2)
    rows = _read_catalog(a.catalog)
    assert [r["pano_id"] for r in rows] == [r["pano_id"] for r in _read_catalog(b.catalog)]
    assert (tmp_path / "a" / "catalog.csv").read_bytes() == (tmp_path / "b" / "catalog.csv").read_bytes()
    for r in rows:
        assert (tmp_path / "a" / r["path"]).read_bytes() == (tmp_path / "b" / r["path"]).read_bytes()
        img = cv2.imread(str(tmp_path / "a" / r["path"]))
        assert img.shape == (64, 128, 3)
    assert set(rows[0]) == {"pano_id", "path", "scene_id", "x_m", "y_m", "z_m", "heading_deg"}
    pos = np.array([[float(r[c]) for c in ("x_m", "y_m", "z_m")] for r in rows])
    head = np.array([float(r["heading_deg"]) for r in rows])
    assert np.all(np.abs(g.wrap_deg(head)) > 1.0) and np.ptp(head) > 10  # non-zero, varying
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert steps.min() < 3.0 < steps.max() and steps.max() < 10.0
    assert np.all((pos[:, 2] > 1.5) & (pos[:, 2] < 2.0))
    # the image really was rendered at the catalogued pose
    scene = synth.load_scenes(tmp_path / "a")[rows[2]["scene_id"]]
    want = synth.render_equirect(scene, pos[2], head[2], 128, 64)
    got = cv2.imread(str(tmp_path / "a" / rows[2]["path"]))
    good = psnr(got, want)
    assert good > 28
    assert psnr(got, synth.render_equirect(scene, pos[1], head[2], 128, 64)) < good - 5  # the neighbour's pose
    assert psnr(got, synth.render_equirect(scene, pos[2], head[1], 128, 64)) < good - 5  # the neighbour's heading
    other = synth.synth_dataset(tmp_path / "c", n_panos=5, spacing_m=3.0, width=128, seed=8, n_scenes=1)
    assert (tmp_path / "a" / "catalog.csv").read_bytes() != open(other.catalog, "rb").read()
    with pytest.raises(DatagenError, match="already exists"):
        synth.synth_dataset(tmp_path / "a", n_panos=5, width=128, seed=7)
    with pytest.raises(DatagenError, match="unknown scene"):
        synth.synth_dataset(tmp_path / "d", kind="moon", n_panos=2, width=128)


def test_geodetic_catalog_round_trips(tmp_path):
    s = synth.synth_dataset(tmp_path / "w", n_panos=4, width=64, seed=2, n_scenes=2, geodetic=True)
    rows = _read_catalog(s.catalog)
    assert {"lat", "lon", "alt_m"} <= set(rows[0]) and "x_m" not in rows[0]
    meta = json.loads((tmp_path / "w" / "synth.json").read_text())
    lat0, lon0, alt0 = meta["origin"]
    enu = g.geodetic_to_enu(*(np.array([float(r[c]) for r in rows]) for c in ("lat", "lon", "alt_m")),
                            lat0, lon0, alt0)
    xyz = synth.synth_dataset(tmp_path / "x", n_panos=4, width=64, seed=2, n_scenes=2)
    ref = np.array([[float(r[c]) for c in ("x_m", "y_m", "z_m")] for r in _read_catalog(xyz.catalog)])
    np.testing.assert_allclose(enu, ref, atol=2e-4)
    assert len({r["scene_id"] for r in rows}) == 2


# --- end to end: synth -> render -> pair, labels of translated pairs ---

def _scene_enu(rows_by_pano, meta, pano_id):
    r = rows_by_pano[pano_id]
    if meta["geodetic"]:
        return g.geodetic_to_enu(float(r["lat"]), float(r["lon"]), float(r["alt_m"]), *meta["origin"])
    return np.array([float(r["x_m"]), float(r["y_m"]), float(r["z_m"])])


@pytest.mark.slow
@pytest.mark.parametrize("geodetic", [False, True])
def test_translated_pair_labels_end_to_end(tmp_path, geodetic):
    from datagen import pairs as pair
    from datagen.views import render
    from datagen.shards.tar import read_shard

    world = tmp_path / "world"
    synth.synth_dataset(world, n_panos=4, spacing_m=3.0, width=512, seed=11, n_scenes=1, geodetic=geodetic)
    data = tmp_path / "data"
    render.render_dataset(world / "catalog.csv", data, views_per_pano=6, size=CROP, fov=90.0, pitch_min=-45.0,
                          pitch_max=45.0, seed=3, workers=1, progress=False)
    pair.pair_dataset(data, max_translation=10.0, pairs_per_pano=2, cross_pairs_per_pano=8, test_pairs=0,
                      seed=0, workers=1, progress=False)
    pairs = pq.read_table(data / "pairs.parquet").to_pylist()
    views = {v["view_id"]: v for v in pq.read_table(data / "views.parquet").to_pylist()}
    meta = json.loads((world / "synth.json").read_text())
    scenes = synth.load_scenes(world)
    cat = {r["pano_id"]: r for r in _read_catalog(world / "catalog.csv")}
    cross = [p for p in pairs if p["pano1"] != p["pano2"]]
    assert len(cross) >= 8
    assert max(p["translation_m"] for p in cross) <= 10.0
    images = {}
    for shard in sorted({p["shard"] for p in cross}):
        for key, sample in read_shard(data / shard):
            images[key] = sample["img2.jpg"]
    checked = 0
    by_view2 = {p["view2"]: p for p in sorted(cross, key=lambda p: p["pair_id"])}  # distinct target images
    pool = sorted(by_view2.values(), key=lambda p: p["translation_m"])
    assert len(pool) >= 8
    for p in [pool[i] for i in np.linspace(0, len(pool) - 1, 8).round().astype(int)]:
        v1, v2 = views[p["view1"]], views[p["view2"]]
        R1 = np.array(v1["rotation"]).reshape(3, 3)
        R_rel = np.array(p["rotation"]).reshape(3, 3)
        t = np.array(p["translation"])
        # camera 2 reconstructed from camera 1 and the labels
        R2 = R_rel @ R1
        np.testing.assert_allclose(R2, np.array(v2["rotation"]).reshape(3, 3), atol=1e-9)
        c1_row = g.enu_to_world(np.array([v1["east_m"], v1["north_m"], v1["up_m"]]))
        c2_row = g.enu_to_world(np.array([v2["east_m"], v2["north_m"], v2["up_m"]]))
        np.testing.assert_allclose(c1_row + R1.T @ t, c2_row, atol=1e-6)
        assert abs(np.linalg.norm(t) - p["translation_m"]) < 1e-9
        # and independently of the render/pair frames: from synth's own position of panorama 1
        c1 = g.enu_to_world(_scene_enu(cat, meta, p["pano1"]))
        c2 = c1 + R1.T @ t
        np.testing.assert_allclose(c2, g.enu_to_world(_scene_enu(cat, meta, p["pano2"])), atol=2e-3)
        c2_enu = np.array([c2[0], c2[2], -c2[1]])
        scene = scenes[p["scene2"]]
        img2 = cv2.imdecode(np.frombuffer(images[p["pair_id"]], np.uint8), cv2.IMREAD_COLOR)
        direct = synth.render_pinhole(scene, c2_enu, R2.T, CROP, CROP, 90.0)
        good = psnr(img2, direct)
        assert good >= 25.0, (p["pair_id"], good)
        # a wrong translation sign puts the camera 2|t| away: visibly different
        c2_wrong = c1 - R1.T @ t
        wrong = synth.render_pinhole(scene, np.array([c2_wrong[0], c2_wrong[2], -c2_wrong[1]]), R2.T,
                                     CROP, CROP, 90.0)
        assert psnr(img2, wrong) < good - 3.0, (p["pair_id"], p["translation_m"], good, psnr(img2, wrong))
        checked += 1
    assert checked == 8


def test_cli_synth(tmp_path):
    from typer.testing import CliRunner

    from datagen.cli import app
    run = CliRunner().invoke
    r = run(app, ["synth", "--out", str(tmp_path / "w"), "--n-panos", "2", "--n-scenes", "1", "--width", "64",
                  "--workers", "1", "--geodetic"])
    assert r.exit_code == 0, r.output
    assert "2 street panoramas" in r.output
    assert "lat" in (tmp_path / "w" / "catalog.csv").read_text().splitlines()[0]
    r = run(app, ["synth", "--out", str(tmp_path / "w"), "--n-panos", "2", "--width", "64"])
    assert r.exit_code == 2 and "already exists" in r.output
    r = run(app, ["synth", "--out", str(tmp_path / "v"), "--geodetic", "--origin", "47,8"])
    assert r.exit_code == 2 and "--origin" in r.output


@pytest.fixture
def no_rendering(monkeypatch):
    """Rendering fails loudly: bad options must be refused before any panorama is rendered."""
    def refuse(*args, **kwargs):
        raise AssertionError("rendered despite bad options")
    monkeypatch.setattr(stage, "map_units", refuse)


@pytest.mark.parametrize("args,needle", [
    (["--width", "100000"], "width 100000 is outside [16, 4096]"),
    (["--width", "8"], "width 8 is outside [16, 4096]"),
    (["--width", "1023"], "width 1023 must be even"),
    (["--supersample", "100"], "supersample 100 is outside [1, 8]"),
    (["--supersample", "0"], "supersample 0 is outside [1, 8]"),
    (["--width", "1024", "--supersample", "8"], "width x supersample 1024 x 8 is above 4096"),
    (["--n-panos", "0"], "n-panos 0 is outside [1, 10000]"),
    (["--n-panos", "10001"], "n-panos 10001 is outside [1, 10000]"),
    (["--n-scenes", "0"], "n-scenes 0 is outside [1, 10000]"),
    (["--n-panos", "2", "--n-scenes", "3"], "n-scenes 3 is above n-panos 2"),
    (["--spacing", "0"], "spacing 0 m is outside [0.1, 100] m"),
    (["--spacing", "100.5"], "spacing 100.5 m is outside [0.1, 100] m"),
    (["--spacing", "nan"], "spacing nan m is outside [0.1, 100] m"),
    (["--n-panos", "102", "--n-scenes", "1", "--spacing", "100"], "path of 10100 m per scene"),
    (["--geodetic", "--n-panos", "11", "--n-scenes", "11"], "n-scenes 11 is outside [1, 10] with geodetic"),
    (["--geodetic", "--origin", "95,0,0"], "origin: latitude 95 is outside [-90, 90]"),
    (["--geodetic", "--origin", "-90.001,0,0"], "origin: latitude -90.001 is outside [-90, 90]"),
    (["--geodetic", "--origin", "47,180.5,0"], "origin: longitude 180.5 is outside [-180, 180]"),
    (["--geodetic", "--origin", "47,-200,0"], "origin: longitude -200 is outside [-180, 180]"),
    (["--geodetic", "--origin", "nan,8,0"], "origin: latitude nan is outside [-90, 90]"),
    (["--geodetic", "--origin", "47,inf,0"], "origin: longitude inf is outside [-180, 180]"),
    (["--geodetic", "--origin", "47,8,1e9"], "origin altitude 1e+09 m is outside [-11000, 100000] m"),
    (["--origin", "95,0,0"], "origin: latitude 95"),  # a bad origin is refused even without --geodetic
    (["--seed", "-1"], "seed -1 is outside [0, 9223372036854775807]"),
    (["--seed", "9223372036854775808"], "seed 9223372036854775808 is outside"),
    (["--workers", "0"], "workers must be >= 1, got 0"),
])
def test_cli_synth_bad_option_is_one_line_exit_2(tmp_path, no_rendering, args, needle):
    from typer.testing import CliRunner

    from datagen.cli import app
    out = tmp_path / "w"
    r = CliRunner().invoke(app, ["synth", "--out", str(out), "--n-panos", "2", "--n-scenes", "1", "--width", "64",
                                 "--workers", "1", *args])
    assert r.exit_code == 2, r.output
    assert r.output.startswith("error: ") and r.output.count("\n") == 1, r.output
    assert needle in r.output, r.output
    assert not out.exists()


@pytest.mark.parametrize("kw", [
    dict(width=4096), dict(width=16), dict(width=512, supersample=8), dict(width=4096, supersample=1),
    dict(spacing_m=0.1), dict(n_panos=101, n_scenes=1, spacing_m=100.0), dict(n_panos=10, n_scenes=10, geodetic=True),
    dict(geodetic=True, origin=(90.0, 180.0, 100000.0)), dict(geodetic=True, origin=(-90.0, -180.0, -11000.0)),
    dict(seed=2 ** 63 - 1),
])
def test_largest_allowed_options_are_accepted(tmp_path, monkeypatch, kw):
    # the bounds are inclusive; rendering is replaced by a stub so that 4096-wide panoramas cost nothing
    units = []
    monkeypatch.setattr(stage, "map_units", lambda fn, todo, workers: units.extend(todo) or [b"jpg"] * len(todo))
    s = synth.synth_dataset(tmp_path / "w", **{"n_panos": 2, "n_scenes": 1, "width": 64, **kw})
    rows = _read_catalog(s.catalog)
    assert len(rows) == len(units) == s.n_panos
    assert all(u[3] == s.width and u[4] == kw.get("supersample", 1) for u in units)
    if kw.get("geodetic"):
        lat = np.array([float(r["lat"]) for r in rows])
        assert np.all(np.abs(lat) <= 90.0)


def test_bounds_in_the_cli_help_are_the_enforced_ones():
    import typer

    from datagen.cli import app
    params = typer.main.get_command(app).commands["synth"].params
    text = " ".join(p.help for p in params if p.help)
    lo, hi = stage.SPACING_RANGE_M
    alt_lo, alt_hi = stage.ALT_RANGE_M
    for bound in (f"1 to {stage.MAX_PANOS}", f"{lo:g} to {hi:g}", f"16 to {stage.MAX_WIDTH}",
                  f"1 to {stage.MAX_SUPERSAMPLE}", f"width x supersample at most {stage.MAX_RAYS_PER_ROW}",
                  f"at most {stage.MAX_GEODETIC_SCENES} with --geodetic", f"{stage.MAX_PATH_M / 1000:g} km of path",
                  "lat in [-90, 90], lon in [-180, 180]", f"alt in [{alt_lo:g}, {alt_hi:g}] m"):
        assert bound in text, bound


def test_enu_to_geodetic_inverts_geodetic_to_enu():
    enu = np.random.default_rng(0).uniform(-1000, 1000, (50, 3)) * [1, 1, 0.05]
    for origin in ((47.3769, 8.5417, 408.0), (-33.9, 151.2, 5.0), (78.2, -15.6, 0.0)):
        lat, lon, alt = g.enu_to_geodetic(enu, *origin)
        np.testing.assert_allclose(g.geodetic_to_enu(lat, lon, alt, *origin), enu, atol=1e-6)
