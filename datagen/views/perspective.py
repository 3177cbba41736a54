"""Equirectangular panorama -> pinhole crop (bilinear), continuous over the seam and the poles.

A `PanoramaSampler` does the per-panorama work once: it picks the pyramid level whose
resolution matches the crop's (so a fine panorama cannot alias), pads that level by wrapping
at +-180 deg and across the poles (so bilinear taps never fall off the image), and keeps the
camera rays. Each `render` then only builds a sampling map for its rotation and remaps.
Conventions (angles, frames, pixel centres) come from `datagen.geometry`.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from datagen import DatagenError
from datagen import geometry as geo
from datagen.sources.panorama import MAX_WIDTH, needed_width

# cv2's atan2 errs by up to ~1.7e-4 rad: sub-0.1-pixel while a level has at most this many
# pixels per radian (4096 px per turn); finer levels use numpy's exact arctan2
FAST_ATAN_MAX_SCALE = 4096 / (2 * math.pi)
WIDE_MAX_WIDTH = 4096
STEP = 4  # coarse-map node spacing, crop pixels
COARSE_TOL = 2.0  # see PanoramaSampler._qmin2
PAD = 2  # bilinear needs one pixel around the image; one more absorbs float round-off


def _check_fov(fov_deg: float) -> float:
    fov = float(fov_deg)
    if not 0.0 < fov < 180.0:
        raise DatagenError(f"fov must be in (0, 180) degrees, got {fov_deg}")
    return fov


def pyramid_level(equi: np.ndarray, target_width: int) -> np.ndarray:
    """The panorama reduced by the largest power of two that keeps it at least target_width wide.

    Area averaging (a box filter over whole pixels for power-of-two factors) keeps the
    geometry exact: output pixel i covers input pixels [f i, f (i + 1)).
    """
    w = equi.shape[1]
    factor = 1
    while w / (2 * factor) >= target_width:
        factor *= 2
    if factor == 1:
        return equi
    lw = max(2, int(round(w / factor)))
    lw += lw & 1
    return cv2.resize(equi, (lw, lw // 2), interpolation=cv2.INTER_AREA)


def pad_panorama(img: np.ndarray, pad: int = PAD, lead: int | None = None, width: int | None = None) -> np.ndarray:
    """Pad by wrapping in longitude and across the poles.

    Output column c shows level column (c - lead) mod w (lead defaults to pad; width, the
    output width, to w + 2 pad), so a source can hold more than one turn. The row above
    row 0 is row 0 shifted by half a turn (going over the pole continues on the opposite
    meridian), likewise below the last row.
    """
    h, w = img.shape[:2]
    lead = pad if lead is None else lead
    width = w + 2 * pad if width is None else width
    assert h >= pad and width >= w + 2 * pad
    out = np.empty((h + 2 * pad, width) + img.shape[2:], img.dtype)
    mid = out[pad:pad + h]
    c = 0
    while c < width:  # whole slices, no index arrays
        j = (c - lead) % w
        n = min(w - j, width - c)
        mid[:, c:c + n] = img[:, j:j + n]
        c += n
    half = w // 2
    for k in range(pad):  # rows are w-periodic, so a half-turn shift is two slice copies
        for dst, row in ((out[pad - 1 - k], out[pad + k]), (out[pad + h + k], out[pad + h - 1 - k])):
            dst[:width - half] = row[half:]
            dst[width - half:] = row[width - w:width - w + half]
    return out


class PanoramaSampler:
    """Renders pinhole crops of one panorama; build once, call `render` per view."""

    def __init__(self, equi: np.ndarray, width: int = 256, height: int = 256, fov_deg: float = 90.0):
        equi = np.asarray(equi)
        if equi.ndim not in (2, 3) or equi.shape[0] < 2 or equi.shape[1] != 2 * equi.shape[0]:
            raise DatagenError(f"panorama must be a 2:1 image, got shape {equi.shape}")
        if equi.shape[1] > MAX_WIDTH:
            raise DatagenError(f"panorama wider than {MAX_WIDTH} px ({equi.shape[1]})")
        if int(width) < 1 or int(height) < 1:
            raise DatagenError(f"crop size must be positive, got {width}x{height}")
        self.width, self.height, self.fov_deg = int(width), int(height), _check_fov(fov_deg)
        level = pyramid_level(equi, needed_width(self.width, self.fov_deg))
        self.level_shape = level.shape
        lh, lw = level.shape[:2]
        # "wide" source: two turns of longitude, so a view's map can be continuous in u (its
        # centre longitude plus -180..180) without a modulo; only for levels up to 4096 wide.
        self._wide = lw <= WIDE_MAX_WIDTH
        # OpenCV's vectorised float-map remap covers 1- and 4-channel 8-bit images but not
        # 3-channel ones (2-3x slower there), so BGR is sampled as BGRA and converted back.
        self._channels = equi.shape[2] if equi.ndim == 3 else 0  # (cv2.resize drops a single channel)
        self._to_bgr = self._channels == 3 and level.dtype == np.uint8
        if self._to_bgr:
            level = cv2.cvtColor(level, cv2.COLOR_BGR2BGRA)
        elif level.ndim == 3 and self._channels == 1:
            level = level[:, :, 0]
        if self._wide:
            src = pad_panorama(level, PAD, lead=lw // 2 + PAD, width=2 * lw + 2 * PAD)
        else:
            src = pad_panorama(level, PAD)
        self._u0 = (lw // 2 if self._wide else 0) + PAD - 0.5  # level longitude -180 deg, in src columns
        self._v0 = PAD - 0.5
        self._src = np.ascontiguousarray(src)
        # radians -> level pixels
        self._su = lw / (2.0 * math.pi)
        self._sv = lh / math.pi
        self._f = geo.focal_px(self.width, self.fov_deg)
        # camera rays (x, y, f) through every pixel centre, kept as the x and y planes
        self._xx, self._yy = self._ray_planes(np.arange(self.width), np.arange(self.height))
        # coarse grid: nodes every STEP pixels, at camera x = STEP k - 1/2 so that cv2.resize's
        # half-pixel convention puts pixel x at node coordinate (x + 1/2) / STEP exactly
        self._coarse = self._wide and min(self.width, self.height) >= 4 * STEP
        if self._coarse:
            nx = math.ceil((self.width - 0.5) / STEP) + 1
            ny = math.ceil((self.height - 0.5) / STEP) + 1
            self._cxx, self._cyy = self._ray_planes(np.arange(nx) * STEP - 0.5, np.arange(ny) * STEP - 0.5)
            self._cinv = (1.0 / np.sqrt(self._cxx.astype(np.float64) ** 2 + self._cyy ** 2 + self._f ** 2)
                          ).astype(np.float32)
            self._csize = (nx * STEP, ny * STEP)
            # interpolation error ~ STEP^2 |d2u/dx2|, which grows as 1 / (f q)^2 near a pole (q = sine
            # of a ray's angle to the polar axis); COARSE_TOL is calibrated against a float64
            # reference so the map stays within 0.1 level pixels (tests/test_perspective.py)
            self._qmin2 = STEP ** 2 * max(self._su, self._sv) / (COARSE_TOL * self._f ** 2)
        self.coarse_views = 0  # how many renders took the coarse-map path (for tests and benches)

    def _ray_planes(self, cols, rows):
        xs = (np.asarray(cols, np.float64) - (self.width - 1) / 2.0).astype(np.float32)
        ys = (np.asarray(rows, np.float64) - (self.height - 1) / 2.0).astype(np.float32)
        return np.meshgrid(xs, ys)

    def rotation(self, yaw_deg, pitch_deg, roll_deg=0.0, heading_deg=0.0, pano_pitch_deg=0.0,
                 pano_roll_deg=0.0) -> np.ndarray:
        """Camera-to-panorama rotation of a view (geometry.camera_to_panorama)."""
        return geo.camera_to_panorama_one(yaw_deg, pitch_deg, roll_deg, heading_deg, pano_pitch_deg, pano_roll_deg)

    def _polar(self, r: np.ndarray, xx: np.ndarray, yy: np.ndarray):
        """(longitude + pi, colatitude, -d_y) in radians of the rays d = r (xx, yy, f).

        Longitude + pi = atan2(-d_x, -d_z) lies in [0, 2 pi), jumping only at the back meridian.
        """
        f = self._f
        (a, b, c), (d, e, g), (h, i, j) = r  # python floats: cheaper to pass to cv2
        nx = cv2.addWeighted(xx, -a, yy, -b, -c * f)
        ny = cv2.addWeighted(xx, -d, yy, -e, -g * f)
        nz = cv2.addWeighted(xx, -h, yy, -i, -j * f)
        if self._su <= FAST_ATAN_MAX_SCALE:
            hyp, lon = cv2.cartToPolar(nz, nx)
            colat = cv2.phase(ny, hyp)
        else:
            lon = np.arctan2(nx, nz)
            lon[lon < 0] += np.float32(2.0 * math.pi)
            hyp = cv2.magnitude(nz, nx)
            colat = np.arctan2(hyp, ny)
        return lon, colat, ny

    def sampling_map(self, rotation: np.ndarray):
        """(map_x, map_y): float32 cv2.remap coordinates into the padded level for camera->panorama R.

        The view's centre longitude is split off (R = Ry(centre) R'), so that in the wide source
        the map of R' plus a constant offset is continuous over the whole view unless it contains
        its own back meridian. A jump there is a jump of exactly one panorama width, which the
        wrapped padding makes harmless (each pixel reads its own neighbourhood).
        When no pole is near the view, the map is computed on a coarse grid and upsampled
        bilinearly (cv2.resize); otherwise (and on the fine levels) at every pixel.
        """
        r = np.asarray(rotation, np.float64).tolist()
        u0 = self._u0
        if self._wide:
            centre = math.atan2(r[0][2], r[2][2])
            c, s = math.cos(centre), math.sin(centre)
            r0, r2 = r[0], r[2]
            r = [[c * r0[k] - s * r2[k] for k in range(3)], r[1], [s * r0[k] + c * r2[k] for k in range(3)]]
            u0 += centre * self._su
        if self._coarse:
            lon, colat, ny = self._polar(r, self._cxx, self._cyy)
            lo, hi, _, _ = cv2.minMaxLoc(lon)
            ylo, yhi, _, _ = cv2.minMaxLoc(cv2.multiply(ny, self._cinv))
            q2 = 1.0 - max(ylo * ylo, yhi * yhi)
            if hi - lo < math.pi and q2 > self._qmin2:
                self.coarse_views += 1
                o, size = STEP // 2, self._csize
                rows, cols = slice(o, o + self.height), slice(o, o + self.width)
                # two single-channel maps remap faster than one two-channel map
                return (cv2.resize(cv2.addWeighted(lon, self._su, lon, 0.0, u0), size)[rows, cols],
                        cv2.resize(cv2.addWeighted(colat, self._sv, colat, 0.0, self._v0), size)[rows, cols])
        lon, colat, _ = self._polar(r, self._xx, self._yy)
        return (cv2.addWeighted(lon, self._su, lon, 0.0, u0),
                cv2.addWeighted(colat, self._sv, colat, 0.0, self._v0))

    def render(self, yaw_deg, pitch_deg, roll_deg=0.0, *, heading_deg=0.0, pano_pitch_deg=0.0,
               pano_roll_deg=0.0) -> np.ndarray:
        r = self.rotation(yaw_deg, pitch_deg, roll_deg, heading_deg, pano_pitch_deg, pano_roll_deg)
        map1, map2 = self.sampling_map(r)
        out = cv2.remap(self._src, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if self._to_bgr:
            return cv2.cvtColor(out, cv2.COLOR_BGRA2BGR)
        if out.ndim == 2 and self._channels:
            return out[:, :, None]
        return out


def e2p(equi, yaw_deg, pitch_deg, roll_deg=0.0, fov_deg=90.0, width=256, height=256) -> np.ndarray:
    """One crop (height, width) of a panorama; for many views of one panorama use PanoramaSampler."""
    return PanoramaSampler(equi, width, height, fov_deg).render(yaw_deg, pitch_deg, roll_deg)
