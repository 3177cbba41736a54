"""Geometry conventions: the one place where they live.

Equirectangular panorama, W x H with W = 2H
    column 0's left edge is longitude -180 deg, the centre column is 0 deg, longitude grows
    to the right (east when the panorama faces north); row 0's top edge is latitude +90.
    Pixel i covers [i, i+1) with its centre at i + 0.5 (continuous coordinates).
    cv2.remap wants "index" coordinates where pixel i's centre is at i; `lonlat_to_pixel`
    returns those.

Frames (all right-handed, OpenCV camera axes: x right, y down, z forward)
    panorama frame P: z = the centre column on the horizon, x = longitude +90, y = down.
    world frame W:    z = north, x = east, y = down (so a panorama with heading h has
                      R_pano_to_world = Ry(h) for zero tilt). Metric positions are given in
                      ENU (x east, y north, z up) and mapped by `enu_to_world`.
    camera frame C:   OpenCV; pixel (u, v) index coordinates, principal point at the centre.

A view has yaw (deg, + = right), pitch (deg, + = up), roll (deg, + = the image content
turns clockwise on screen), and a horizontal fov. Its camera-to-frame rotation is
    R_c2w = Ry(yaw) @ Rx(pitch) @ Rz(-roll)
and the manifests store R = R_c2w.T (world to camera). The relative rotation of a pair is
    R_rel = R2 @ R1.T   (camera-1 coordinates to camera-2 coordinates).

Gravity in a camera is the world's down direction (+y) in camera coordinates, R (0, 1, 0);
a zero-pitch, zero-roll camera sees it as (0, 1, 0), image down. Lens models (pixel <-> ray) are in
`datagen.cameras`, with the same pixel convention as `intrinsics` here.

Labels: angles wrap to [-180, 180); bin k of 360 covers [-180 + k, -179 + k) deg.
Overlap class from the geodesic angle of R_rel: large < 45 <= small <= 90 < none.
"""
from __future__ import annotations

import math

import numpy as np

from datagen import DatagenError

NUM_BINS = 360
OVERLAP_CLASSES = ("large", "small", "none")
LARGE_MAX_DEG = 45.0
SMALL_MAX_DEG = 90.0

# WGS84
_WGS84_A = 6378137.0
_WGS84_F = 1.0 / 298.257223563
_WGS84_E2 = _WGS84_F * (2.0 - _WGS84_F)


# --- elementary rotations (degrees, broadcast over arrays; result shape (..., 3, 3)) ---

def _stack(rows) -> np.ndarray:
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def _rotation(deg, i: int, j: int, sign: float) -> np.ndarray:
    """Rotation about the axis other than i, j: c on (i, i) and (j, j), sign*s on (i, j), -sign*s
    on (j, i), 1 on the axis; filled in place (np.stack of 9 planes costs 3x as much)."""
    a = np.deg2rad(np.asarray(deg, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    k = 3 - i - j
    out[..., k, k] = 1.0
    out[..., i, i] = c
    out[..., j, j] = c
    out[..., i, j] = s if sign > 0 else -s
    out[..., j, i] = -s if sign > 0 else s
    return out


def rot_x(deg) -> np.ndarray:
    return _rotation(deg, 1, 2, -1.0)   # [[1, 0, 0], [0, c, -s], [0, s, c]]


def rot_y(deg) -> np.ndarray:
    return _rotation(deg, 0, 2, 1.0)    # [[c, 0, s], [0, 1, 0], [-s, 0, c]]


def rot_z(deg) -> np.ndarray:
    return _rotation(deg, 0, 1, -1.0)   # [[c, -s, 0], [s, c, 0], [0, 0, 1]]


# --- camera and panorama orientation ---

def camera_to_world(yaw_deg, pitch_deg, roll_deg=0.0) -> np.ndarray:
    """R_c2w = Ry(yaw) Rx(pitch) Rz(-roll): camera directions to the frame yaw/pitch live in."""
    yaw, pitch, roll = np.broadcast_arrays(
        np.asarray(yaw_deg, float), np.asarray(pitch_deg, float), np.asarray(roll_deg, float))
    return rot_y(yaw) @ rot_x(pitch) @ rot_z(-roll)


def world_to_camera(yaw_deg, pitch_deg, roll_deg=0.0) -> np.ndarray:
    """R = R_c2w.T, the rotation stored in manifests (OpenCV axes)."""
    return np.swapaxes(camera_to_world(yaw_deg, pitch_deg, roll_deg), -1, -2)


def panorama_to_world(heading_deg=0.0, pano_pitch_deg=0.0, pano_roll_deg=0.0) -> np.ndarray:
    """Orientation of a panorama's frame P in the world frame W (same convention as a camera)."""
    return camera_to_world(heading_deg, pano_pitch_deg, pano_roll_deg)


def camera_to_panorama(yaw_deg, pitch_deg, roll_deg=0.0, heading_deg=0.0,
                       pano_pitch_deg=0.0, pano_roll_deg=0.0) -> np.ndarray:
    """Rotation the renderer uses: camera rays to panorama-frame directions.

    yaw/pitch/roll are world-frame angles relative to the heading (world yaw = heading + yaw);
    the panorama's tilt is undone so crops are upright in the world.
    """
    r_c2w = camera_to_world(np.asarray(heading_deg, float) + yaw_deg, pitch_deg, roll_deg)
    r_p2w = panorama_to_world(heading_deg, pano_pitch_deg, pano_roll_deg)
    return np.swapaxes(r_p2w, -1, -2) @ r_c2w


def _scalar_c2w(yaw: float, pitch: float, roll: float) -> list:
    """Ry(yaw) Rx(pitch) Rz(-roll) multiplied out, as nested lists (no numpy overhead per view)."""
    cy, sy = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    cp, sp = math.cos(math.radians(pitch)), math.sin(math.radians(pitch))
    c, s = math.cos(math.radians(roll)), -math.sin(math.radians(roll))
    return [[cy * c + sy * sp * s, -cy * s + sy * sp * c, sy * cp],
            [cp * s, cp * c, -sp],
            [-sy * c + cy * sp * s, sy * s + cy * sp * c, cy * cp]]


def camera_to_panorama_one(yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0, heading_deg: float = 0.0,
                           pano_pitch_deg: float = 0.0, pano_roll_deg: float = 0.0) -> np.ndarray:
    """`camera_to_panorama` for a single view (scalars in, 3x3 out), for the renderer's per-view path."""
    if pano_pitch_deg == 0.0 and pano_roll_deg == 0.0:  # Ry(h)^T Ry(h + yaw) = Ry(yaw)
        return np.array(_scalar_c2w(float(yaw_deg), float(pitch_deg), float(roll_deg)))
    r = _scalar_c2w(float(heading_deg) + float(yaw_deg), float(pitch_deg), float(roll_deg))
    p = _scalar_c2w(float(heading_deg), float(pano_pitch_deg), float(pano_roll_deg))
    return np.array([[sum(p[k][i] * r[k][j] for k in range(3)) for j in range(3)] for i in range(3)])


def gravity_in_camera(r_w2c: np.ndarray) -> np.ndarray:
    """Gravity (world down, +y of the world frame) in camera coordinates: R (0, 1, 0), the middle
    column of each world-to-camera rotation (..., 3, 3); unit. The world's up is its negative."""
    return np.asarray(r_w2c, np.float64)[..., :, 1]


def relative_rotation(r1_w2c: np.ndarray, r2_w2c: np.ndarray) -> np.ndarray:
    """R_rel = R2 R1^T: camera-1 coordinates to camera-2 coordinates."""
    return r2_w2c @ np.swapaxes(r1_w2c, -1, -2)


def geodesic_deg(r: np.ndarray) -> np.ndarray:
    """Rotation angle of R (or of R_a^T R_b given as one matrix), degrees in [0, 180]."""
    tr = np.trace(r, axis1=-2, axis2=-1)
    return np.rad2deg(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def rotation_error_deg(r_pred: np.ndarray, r_true: np.ndarray) -> np.ndarray:
    return geodesic_deg(np.swapaxes(r_pred, -1, -2) @ r_true)


def overlap_class(angle_deg):
    """'large' below 45 deg, 'small' from 45 to 90 deg, 'none' above 90 deg."""
    a = np.asarray(angle_deg, float)
    out = np.where(a < LARGE_MAX_DEG, "large", np.where(a <= SMALL_MAX_DEG, "small", "none"))
    return out.item() if out.ndim == 0 else out


# --- angles and bins ---

def wrap_deg(a):
    """Wrap to [-180, 180)."""
    return (np.asarray(a, float) + 180.0) % 360.0 - 180.0


def angle_to_bin(a):
    """Bin k of NUM_BINS covers [-180 + k, -179 + k) degrees."""
    k = np.floor(wrap_deg(a) + 180.0).astype(np.int64)
    return np.clip(k, 0, NUM_BINS - 1)  # guards float round-up at 180 - eps


def bin_to_angle(k):
    """Centre of bin k, degrees."""
    return -180.0 + np.asarray(k, float) + 0.5


# --- equirectangular <-> directions ---

def lonlat_to_direction(lon_deg, lat_deg) -> np.ndarray:
    """Unit direction in the panorama frame (x right, y down, z = centre column)."""
    lon, lat = np.deg2rad(np.asarray(lon_deg, float)), np.deg2rad(np.asarray(lat_deg, float))
    c = np.cos(lat)
    return np.stack([c * np.sin(lon), -np.sin(lat), c * np.cos(lon)], axis=-1)


def direction_to_lonlat(d: np.ndarray):
    """(lon, lat) in degrees of directions (..., 3); lon in [-180, 180]."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    lon = np.rad2deg(np.arctan2(x, z))
    lat = np.rad2deg(np.arctan2(-y, np.hypot(x, z)))
    return lon, lat


def lonlat_to_pixel(lon_deg, lat_deg, width: int, height: int):
    """Index coordinates (pixel i's centre at i), as cv2.remap takes them."""
    u = (np.asarray(lon_deg, float) + 180.0) / 360.0 * width - 0.5
    v = (90.0 - np.asarray(lat_deg, float)) / 180.0 * height - 0.5
    return u, v


def pixel_to_lonlat(u, v, width: int, height: int):
    """Inverse of `lonlat_to_pixel` (index coordinates)."""
    lon = (np.asarray(u, float) + 0.5) / width * 360.0 - 180.0
    lat = 90.0 - (np.asarray(v, float) + 0.5) / height * 180.0
    return lon, lat


# --- pinhole camera ---

def focal_px(width: int, fov_deg: float) -> float:
    """Focal length in pixels for a horizontal fov (square pixels)."""
    return (width / 2.0) / np.tan(np.deg2rad(fov_deg) / 2.0)


def intrinsics(width: int, height: int, fov_deg: float) -> np.ndarray:
    """K in OpenCV's index convention (pixel centres at integers)."""
    f = focal_px(width, fov_deg)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def camera_rays(width: int, height: int, fov_deg: float, dtype=np.float64) -> np.ndarray:
    """Unnormalised rays (H, W, 3) through every pixel centre, z = 1 ... scaled by f."""
    f = focal_px(width, fov_deg)
    x = np.arange(width, dtype=dtype) - (width - 1) / 2.0
    y = np.arange(height, dtype=dtype) - (height - 1) / 2.0
    xx, yy = np.meshgrid(x, y)
    return np.stack([xx, yy, np.full_like(xx, f)], axis=-1)


def project(points_cam: np.ndarray, width: int, height: int, fov_deg: float):
    """Camera-frame points (..., 3) to index pixel coordinates (u, v) and a z > 0 mask."""
    K = intrinsics(width, height, fov_deg)
    z = points_cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * points_cam[..., 0] / z + K[0, 2]
        v = K[1, 1] * points_cam[..., 1] / z + K[1, 2]
    return u, v, z > 0


# --- positions ---

def enu_to_world(enu: np.ndarray) -> np.ndarray:
    """ENU metres (east, north, up) to world-frame coordinates (east, down, north)."""
    enu = np.asarray(enu, float)
    return np.stack([enu[..., 0], -enu[..., 2], enu[..., 1]], axis=-1)


def check_geodetic(lat_deg, lon_deg, where: str) -> None:
    """Refuse any latitude outside [-90, 90] or longitude outside [-180, 180] (NaN and inf included).

    Works on scalars and arrays; the one-line DatagenError names `where` and the first bad value.
    (A latitude of 95 would otherwise wrap over the pole and mirror east and north.)
    """
    for name, values, limit in (("latitude", lat_deg, 90.0), ("longitude", lon_deg, 180.0)):
        v = np.asarray(values, float).ravel()
        bad = ~(np.abs(v) <= limit)
        if bad.any():
            x = float(v[np.argmax(bad)])
            shown = f"{x:g}" if float(f"{x:g}") == x else repr(x)  # all digits where %g would round
            raise DatagenError(f"{where}: {name} {shown} is outside [-{limit:g}, {limit:g}]")


def geodetic_to_ecef(lat_deg, lon_deg, alt_m, *, where: str = "lat/lon") -> np.ndarray:
    """WGS84 latitude, longitude (degrees, checked with `check_geodetic`) and altitude to ECEF metres."""
    check_geodetic(lat_deg, lon_deg, where)
    lat, lon = np.deg2rad(np.asarray(lat_deg, float)), np.deg2rad(np.asarray(lon_deg, float))
    alt = np.asarray(alt_m, float)
    n = _WGS84_A / np.sqrt(1.0 - _WGS84_E2 * np.sin(lat) ** 2)
    return np.stack([(n + alt) * np.cos(lat) * np.cos(lon),
                     (n + alt) * np.cos(lat) * np.sin(lon),
                     (n * (1.0 - _WGS84_E2) + alt) * np.sin(lat)], axis=-1)


def geodetic_to_enu(lat_deg, lon_deg, alt_m, lat0_deg: float, lon0_deg: float, alt0_m: float) -> np.ndarray:
    """WGS84 to a local east-north-up frame at (lat0, lon0, alt0); exact (through ECEF)."""
    d = (geodetic_to_ecef(lat_deg, lon_deg, alt_m)
         - geodetic_to_ecef(lat0_deg, lon0_deg, alt0_m, where="ENU origin"))
    lat0, lon0 = np.deg2rad(lat0_deg), np.deg2rad(lon0_deg)
    sl, cl, sp, cp = np.sin(lon0), np.cos(lon0), np.sin(lat0), np.cos(lat0)
    east = -sl * d[..., 0] + cl * d[..., 1]
    north = -sp * cl * d[..., 0] - sp * sl * d[..., 1] + cp * d[..., 2]
    up = cp * cl * d[..., 0] + cp * sl * d[..., 1] + sp * d[..., 2]
    return np.stack([east, north, up], axis=-1)


def enu_to_geodetic(enu: np.ndarray, lat0_deg: float, lon0_deg: float, alt0_m: float):
    """Inverse of `geodetic_to_enu`: (lat, lon, alt) arrays; sub-millimetre (fixed-point on latitude)."""
    enu = np.asarray(enu, float)
    lat0, lon0 = np.deg2rad(lat0_deg), np.deg2rad(lon0_deg)
    sl, cl, sp, cp = np.sin(lon0), np.cos(lon0), np.sin(lat0), np.cos(lat0)
    e, n, u = enu[..., 0], enu[..., 1], enu[..., 2]
    p0 = geodetic_to_ecef(lat0_deg, lon0_deg, alt0_m, where="ENU origin")
    x = p0[0] - sl * e - sp * cl * n + cp * cl * u
    y = p0[1] + cl * e - sp * sl * n + cp * sl * u
    z = p0[2] + cp * n + sp * u
    lon = np.arctan2(y, x)
    r = np.hypot(x, y)
    lat = np.arctan2(z, r * (1.0 - _WGS84_E2))
    for _ in range(6):
        nn = _WGS84_A / np.sqrt(1.0 - _WGS84_E2 * np.sin(lat) ** 2)
        alt = r / np.cos(lat) - nn
        lat = np.arctan2(z, r * (1.0 - _WGS84_E2 * nn / (nn + alt)))
    nn = _WGS84_A / np.sqrt(1.0 - _WGS84_E2 * np.sin(lat) ** 2)
    return np.rad2deg(lat), np.rad2deg(lon), r / np.cos(lat) - nn


# --- the reference code's convention (RuojinCai/ExtremeRotation_code) ---

# Its matrices live in an (up, right, forward) frame; this maps those coordinates to OpenCV's.
REFERENCE_TO_OPENCV = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def reference_matrix(x_rad, y_rad) -> np.ndarray:
    """The reference code's per-view matrix M = Ry(-y) Rx(x), x = yaw and y = pitch in radians.

    Its relative rotation M2 M1^T is ours expressed in its frame:
    R_rel = P (M2 M1^T) P^T with P = REFERENCE_TO_OPENCV.
    """
    x, y = np.broadcast_arrays(np.asarray(x_rad, float), np.asarray(y_rad, float))
    c1, s1, c2, s2 = np.cos(x), np.sin(x), np.cos(-y), np.sin(-y)
    z = np.zeros_like(x)
    return _stack([(c2, s1 * s2, c1 * s2), (z, c1, -s1), (-s2, s1 * c2, c1 * c2)])


def reference_to_opencv(m: np.ndarray) -> np.ndarray:
    """Express a reference-frame rotation in OpenCV camera axes."""
    p = REFERENCE_TO_OPENCV
    return p @ m @ p.T


def rotation_from_labels(rel_yaw_deg, pitch1_deg, pitch2_deg) -> np.ndarray:
    """R_rel of two zero-roll views from the reference model's three targets.

    R_rel = R2 R1^T = Rx(-pitch2) Ry(-rel_yaw) Rx(pitch1); only the yaw difference matters.
    """
    return world_to_camera(rel_yaw_deg, pitch2_deg) @ camera_to_world(0.0, pitch1_deg)
