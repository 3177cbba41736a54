"""The conventions in datagen/geometry.py, checked against independent constructions."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen import DatagenError
from datagen import geometry as g

RNG = np.random.default_rng(1234)


def test_view_forward_axis_points_at_yaw_and_pitch():
    yaw, pitch = RNG.uniform(-180, 180, 50), RNG.uniform(-89, 89, 50)
    fwd = g.camera_to_world(yaw, pitch) @ np.array([0.0, 0.0, 1.0])
    lon, lat = g.direction_to_lonlat(fwd)
    np.testing.assert_allclose(np.abs(g.wrap_deg(lon - yaw + 90) - 90), 0, atol=1e-9)
    np.testing.assert_allclose(lat, pitch, atol=1e-9)


def test_signs_right_up_clockwise():
    # yaw +: content to the right of centre comes to the centre
    u, v, _ = g.project(g.world_to_camera(0, 0) @ g.lonlat_to_direction(10, 0), 256, 256, 90)
    assert u > 127.5 + 10 and abs(v - 127.5) < 1e-6
    u, v, _ = g.project(g.world_to_camera(10, 0) @ g.lonlat_to_direction(10, 0), 256, 256, 90)
    assert abs(u - 127.5) < 1e-9
    # pitch +: the camera looks up, so a point above the horizon moves down to the centre
    u, v, _ = g.project(g.world_to_camera(0, 20) @ g.lonlat_to_direction(0, 20), 256, 256, 90)
    assert abs(v - 127.5) < 1e-9
    u, v, _ = g.project(g.world_to_camera(0, 0) @ g.lonlat_to_direction(0, 20), 256, 256, 90)
    assert v < 127.5 - 10  # above centre: image y grows downwards
    # roll +: content turns clockwise on screen (right of centre goes down)
    u, v, _ = g.project(g.world_to_camera(0, 0, 30) @ g.lonlat_to_direction(10, 0), 256, 256, 90)
    assert u > 127.5 and v > 127.5
    ang = np.degrees(np.arctan2(v - 127.5, u - 127.5))
    assert abs(ang - 30) < 1e-6


def test_matches_scipy_euler_construction():
    yaw, pitch, roll = RNG.uniform(-180, 180, 20), RNG.uniform(-60, 60, 20), RNG.uniform(-40, 40, 20)
    # intrinsic rotations about the camera's y (down), then x (right), then z (forward)
    ref = Rotation.from_euler("YXZ", np.stack([yaw, pitch, -roll], 1), degrees=True).as_matrix()
    np.testing.assert_allclose(g.camera_to_world(yaw, pitch, roll), ref, atol=1e-12)


def test_relative_rotation_maps_camera1_to_camera2():
    y, p = RNG.uniform(-180, 180, (30, 2)), RNG.uniform(-45, 45, (30, 2))
    r1, r2 = g.world_to_camera(y[:, 0], p[:, 0]), g.world_to_camera(y[:, 1], p[:, 1])
    rel = g.relative_rotation(r1, r2)
    d_world = g.lonlat_to_direction(RNG.uniform(-180, 180, 30), RNG.uniform(-80, 80, 30))
    d1 = np.einsum("nij,nj->ni", r1, d_world)
    d2 = np.einsum("nij,nj->ni", r2, d_world)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", rel, d1), d2, atol=1e-12)
    np.testing.assert_allclose(g.rotation_from_labels(y[:, 1] - y[:, 0], p[:, 0], p[:, 1]), rel, atol=1e-12)


def test_reference_code_matrix_agrees():
    y, p = RNG.uniform(-np.pi, np.pi, (40, 2)), RNG.uniform(-0.8, 0.8, (40, 2))
    m1, m2 = g.reference_matrix(y[:, 0], p[:, 0]), g.reference_matrix(y[:, 1], p[:, 1])
    ref_rel = m2 @ np.swapaxes(m1, -1, -2)  # compute_gt_rmat in the reference code
    ours = g.relative_rotation(g.world_to_camera(np.degrees(y[:, 0]), np.degrees(p[:, 0])),
                               g.world_to_camera(np.degrees(y[:, 1]), np.degrees(p[:, 1])))
    np.testing.assert_allclose(g.reference_to_opencv(ref_rel), ours, atol=1e-12)
    np.testing.assert_allclose(g.geodesic_deg(ref_rel), g.geodesic_deg(ours), atol=1e-9)


def test_geodesic_and_overlap_classes():
    assert g.geodesic_deg(g.rot_y(37.0)) == pytest.approx(37.0)
    assert g.geodesic_deg(g.rot_x(179.0) @ g.rot_z(0.0)) == pytest.approx(179.0)
    assert [str(c) for c in g.overlap_class([0, 44.99, 45, 90, 90.01, 180])] == \
        ["large", "large", "small", "small", "none", "none"]


def test_bins_cover_one_degree_each():
    assert g.angle_to_bin(-180.0) == 0 and g.angle_to_bin(-179.01) == 0 and g.angle_to_bin(-179.0) == 1
    assert g.angle_to_bin(179.999) == 359 and g.angle_to_bin(180.0) == 0  # 180 wraps to -180
    assert g.angle_to_bin(0.0) == 180 and g.angle_to_bin(-0.5) == 179
    k = np.arange(360)
    np.testing.assert_array_equal(g.angle_to_bin(g.bin_to_angle(k)), k)


def test_equirect_pixel_convention():
    # column 0's left edge is -180, the centre column's left edge is 0; pixel centres at i + 0.5
    lon, lat = g.pixel_to_lonlat(np.array([-0.5, 511.5, 0.0]), np.array([-0.5, 255.5, 0.0]), 1024, 512)
    np.testing.assert_allclose(lon, [-180.0, 0.0, -180 + 360 / 1024 / 2])
    np.testing.assert_allclose(lat, [90.0, 0.0, 90 - 180 / 512 / 2])
    u, v = g.lonlat_to_pixel(lon, lat, 1024, 512)
    np.testing.assert_allclose(u, [-0.5, 511.5, 0.0], atol=1e-9)
    np.testing.assert_allclose(v, [-0.5, 255.5, 0.0], atol=1e-9)


def test_heading_turns_the_panorama_and_tilt_is_undone():
    # heading 90: the centre column faces east (world +x)
    d = g.panorama_to_world(90.0) @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(d, [1, 0, 0], atol=1e-12)
    # a view's world direction does not depend on the panorama's tilt
    r = g.camera_to_panorama(20, 10, 0, heading_deg=30, pano_pitch_deg=5, pano_roll_deg=-3)
    world = g.panorama_to_world(30, 5, -3) @ r
    np.testing.assert_allclose(world, g.camera_to_world(50, 10, 0), atol=1e-12)


def test_enu_and_geodetic():
    np.testing.assert_allclose(g.enu_to_world([1.0, 2.0, 3.0]), [1.0, -3.0, 2.0])
    # 0.001 deg of latitude is ~111.2 m north; chord length equals the ECEF distance exactly
    lat0, lon0 = 48.0, 11.0
    lat, lon, alt = lat0 + RNG.uniform(-0.005, 0.005, 20), lon0 + RNG.uniform(-0.005, 0.005, 20), RNG.uniform(0, 30, 20)
    enu = g.geodetic_to_enu(lat, lon, alt, lat0, lon0, 0.0)
    ecef = g.geodetic_to_ecef(lat, lon, alt)
    d_enu = np.linalg.norm(enu[:, None] - enu[None], axis=-1)
    d_ecef = np.linalg.norm(ecef[:, None] - ecef[None], axis=-1)
    np.testing.assert_allclose(d_enu, d_ecef, atol=1e-6)
    north = g.geodetic_to_enu(lat0 + 0.001, lon0, 0.0, lat0, lon0, 0.0)
    assert north[0] == pytest.approx(0.0, abs=1e-6) and 111.0 < north[1] < 111.4 and abs(north[2]) < 0.01


def test_check_geodetic_refuses_out_of_range_and_non_finite_lat_lon():
    # the closed ranges are accepted, scalars and arrays alike
    g.check_geodetic(90.0, -180.0, "x")
    g.check_geodetic(np.array([[-90.0, 0.0], [45.5, 90.0]]), np.array([[180.0, -180.0], [0.0, 7.0]]), "x")
    just_over = np.nextafter(90.0, 100.0)
    for lat, lon, needle in [(just_over, 0.0, "here: latitude 90.00000000000001 is outside [-90, 90]"),
                             (-95.0, 0.0, "here: latitude -95 is outside [-90, 90]"),
                             (0.0, np.nextafter(-180.0, -200.0), "here: longitude -180.00000000000003 is outside"),
                             (0.0, 360.0, "here: longitude 360 is outside [-180, 180]"),
                             (np.nan, 0.0, "here: latitude nan"), (0.0, -np.inf, "here: longitude -inf"),
                             ([10.0, 95.0, -100.0], [0.0, 0.0, 0.0], "here: latitude 95 is outside"),  # the first
                             ([10.0, 20.0], [[0.0, 1.0], [2.0, 181.0]], "here: longitude 181 is outside")]:
        with pytest.raises(DatagenError) as e:
            g.check_geodetic(lat, lon, "here")
        assert str(e.value).startswith(needle) and "\n" not in str(e.value), (str(e.value), needle)
    # every lat/lon entering the conversions is checked: points and origins
    with pytest.raises(DatagenError, match="latitude 95 is outside"):
        g.geodetic_to_ecef(95.0, 0.0, 0.0)
    with pytest.raises(DatagenError, match=r"lat/lon: latitude 91 is outside"):
        g.geodetic_to_enu(np.array([47.0, 91.0]), np.array([8.0, 8.0]), np.zeros(2), 47.0, 8.0, 0.0)
    with pytest.raises(DatagenError, match=r"ENU origin: longitude 181 is outside"):
        g.geodetic_to_enu(47.0, 8.0, 0.0, 47.0, 181.0, 0.0)
    with pytest.raises(DatagenError, match=r"ENU origin: latitude 95 is outside"):
        g.enu_to_geodetic(np.zeros((2, 3)), 95.0, 0.0, 0.0)


def test_intrinsics_and_rays():
    K = g.intrinsics(256, 256, 90.0)
    assert K[0, 0] == pytest.approx(128.0) and K[0, 2] == pytest.approx(127.5)
    rays = g.camera_rays(256, 256, 90.0)
    u, v, ok = g.project(rays, 256, 256, 90.0)
    assert ok.all()
    np.testing.assert_allclose(u, np.broadcast_to(np.arange(256.0), (256, 256)), atol=1e-9)
    np.testing.assert_allclose(v, np.broadcast_to(np.arange(256.0)[:, None], (256, 256)), atol=1e-9)


def test_elementary_rotations_are_bit_for_bit_the_stacked_matrices():
    """rot_x/y/z fill their matrices in place; the values, signed zeros and NaNs included, are
    those of stacking (c, s, 0, 1) planes, which is what every label was computed from."""
    def stacked(deg, which):
        a = np.deg2rad(np.asarray(deg, dtype=np.float64))
        c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
        rows = {"x": [(o, z, z), (z, c, -s), (z, s, c)], "y": [(c, z, s), (z, o, z), (-s, z, c)],
                "z": [(c, -s, z), (s, c, z), (z, z, o)]}[which]
        return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)
    rng = np.random.default_rng(0)
    deg = np.r_[rng.uniform(-720, 720, 20000), 0.0, -0.0, 90.0, -90.0, 180.0, -180.0, np.nan, np.inf]
    with np.errstate(invalid="ignore"):
        for which, fn in (("x", g.rot_x), ("y", g.rot_y), ("z", g.rot_z)):
            for d in (deg, deg[:20000].reshape(-1, 4), -0.0, 33.0):
                want, got = stacked(d, which), fn(d)
                assert got.shape == want.shape and np.array_equal(got.view(np.uint64), want.view(np.uint64))
