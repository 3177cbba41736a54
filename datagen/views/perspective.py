"""Equirectangular panorama -> a camera's crop (bilinear), continuous over the seam and the poles.

The renderer is "rays of the camera -> rotation -> panorama sample": a camera (`datagen.cameras`:
pinhole, radial, division, kb, ucm) gives the ray through every pixel centre, the view's rotation
turns it into the panorama frame, and its longitude and colatitude are sampled. A
`PanoramaSampler` does the per-panorama work once: it picks, per view, the pyramid level whose
resolution matches the crop's (so a fine panorama cannot alias), pads that level by wrapping at
+-180 deg and across the poles (so bilinear taps never fall off the image), and keeps each
camera's rays. Each `render` then only builds a sampling map for its rotation and remaps.
Pixels outside the camera's valid field get FILL. Conventions (angles, frames, pixel centres)
come from `datagen.geometry`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from datagen import DatagenError
from datagen import geometry as geo
from datagen.cameras import Camera, Pinhole
from datagen.views.levels import PAD, pad_panorama, pyramid_level
from datagen.views.rays import Grid, Rays, centre_error, ray_planes, unit_planes
from datagen.sources.panorama import MAX_WIDTH, needed_width

# cv2's atan2 errs by up to ~1.7e-4 rad: sub-0.1-pixel while a level has at most this many
# pixels per radian (4096 px per turn); finer levels use numpy's exact arctan2
FAST_ATAN_MAX_SCALE = 4096 / (2 * math.pi)
WIDE_MAX_WIDTH = 4096
STEP = 4  # coarse-map node spacing, crop pixels
COARSE_STEPS = (STEP, 2)  # the grids a coarse map may use: the second only where it is measured (coarse_check)
COARSE_TOL = 2.0  # see PanoramaSampler.sampling_maps (qmin2)
COARSE_CHECK_TOL = 0.08  # non-planar cameras: largest coarse-map error at the cells' centres, level pixels
FILL = 0  # the value of pixels whose ray is outside the camera's valid field


def _check_fov(fov_deg: float) -> float:
    fov = float(fov_deg)
    if not 0.0 < fov < 180.0:
        raise DatagenError(f"fov must be in (0, 180) degrees, got {fov_deg}")
    return fov


@dataclass
class _Level:
    """One pyramid level of the panorama, padded (and widened to two turns when small enough)."""

    shape: tuple
    wide: bool
    src: np.ndarray
    u0: float  # level longitude -180 deg, in src columns
    v0: float
    su: float  # radians -> level pixels
    sv: float


class PanoramaSampler:
    """Renders crops of one panorama; build once, call `render` per view.

    A view is a camera (`datagen.cameras`, default: the pinhole of width x height and horizontal
    fov_deg) and a rotation: the camera's rays through every pixel centre, turned into the
    panorama frame, give the longitude and colatitude to sample. Levels and rays are cached, so
    views that share a camera or a pyramid level share their set-up. coarse_check: see
    `sampling_maps`; hfov_deg: `camera`'s horizontal fov if known exactly (it picks the level)."""

    def __init__(self, equi: np.ndarray, width: int = 256, height: int = 256, fov_deg: float = 90.0,
                 camera: Camera | None = None, coarse_check: bool = False, hfov_deg: float | None = None):
        equi = np.asarray(equi)
        if equi.ndim not in (2, 3) or equi.shape[0] < 2 or equi.shape[1] != 2 * equi.shape[0]:
            raise DatagenError(f"panorama must be a 2:1 image, got shape {equi.shape}")
        if equi.shape[1] > MAX_WIDTH:
            raise DatagenError(f"panorama wider than {MAX_WIDTH} px ({equi.shape[1]})")
        if camera is None:
            if int(width) < 1 or int(height) < 1:
                raise DatagenError(f"crop size must be positive, got {width}x{height}")
            camera = Pinhole.from_fov(int(width), int(height), _check_fov(fov_deg))
            nominal = fov_deg
        else:
            nominal = hfov_deg  # the camera's horizontal fov if the caller has it exactly (else computed)
        self.camera = camera
        self.width, self.height = camera.width, camera.height
        self.fov_deg = camera_hfov(camera, nominal)
        self._equi = equi
        # OpenCV's vectorised float-map remap covers 1- and 4-channel 8-bit images but not
        # 3-channel ones (2-3x slower there), so BGR is sampled as BGRA and converted back.
        self._channels = equi.shape[2] if equi.ndim == 3 else 0  # (cv2.resize drops a single channel)
        self._to_bgr = self._channels == 3 and equi.dtype == np.uint8
        self._levels: dict[int, _Level] = {}
        self._planar: dict[tuple, Rays] = {}
        self._cinv: dict[tuple, np.ndarray] = {}
        self._rays: dict[Camera, Rays] = {}
        self._default_level = self._level_for(camera, self.fov_deg)
        self._hfov_seen = self.fov_deg  # (a view of the default camera passing this fov shares its level)
        self.level_shape = self._default_level.shape
        self.coarse_views = 0  # how many renders took the coarse-map path (for tests and benches)
        self._default_rays = self._planar_rays(camera) if camera.PLANAR else None
        # a planar view the curvature bound sends to the per-pixel map may still take the coarse one
        # when its error, measured at the cells' centres, is small (off for the default camera, whose
        # bytes are pinned to the bound alone)
        self.coarse_check = coarse_check

    def level_shape_for(self, camera: Camera, hfov_deg: float | None = None) -> tuple:
        """The shape of the pyramid level a view through `camera` samples."""
        return self._level_for(camera, hfov_deg).shape

    # --- per panorama: pyramid levels ---

    def _level_for(self, camera: Camera, hfov: float | None = None) -> _Level:
        hfov = camera_hfov(camera) if hfov is None else hfov
        return self._level(needed_width(camera.width, hfov))

    def _level(self, target_width: int) -> _Level:
        w, factor = self._equi.shape[1], 1
        while w / (2 * factor) >= target_width:  # pyramid_level's factor, to find a level built already
            factor *= 2
        level = self._levels.get(factor)
        if level is not None:
            return level
        img = pyramid_level(self._equi, target_width)
        lh, lw = img.shape[:2]
        # "wide" source: two turns of longitude, so a view's map can be continuous in u (its
        # centre longitude plus -180..180) without a modulo; only for levels up to 4096 wide.
        wide = lw <= WIDE_MAX_WIDTH
        if self._to_bgr:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2BGRA)
        elif img.ndim == 3 and self._channels == 1:
            img = img[:, :, 0]
        if wide:
            src = pad_panorama(img, PAD, lead=lw // 2 + PAD, width=2 * lw + 2 * PAD)
        else:
            src = pad_panorama(img, PAD)
        u0 = (lw // 2 if wide else 0) + PAD - 0.5
        v0 = PAD - 0.5
        level = _Level((lh, lw) + self._equi.shape[2:], wide, np.ascontiguousarray(src), u0, v0,
                       lw / (2.0 * math.pi), lh / math.pi)
        self._levels[factor] = level
        return level

    # --- per camera: rays ---

    def _planar_rays(self, camera: Camera) -> Rays:
        ratio = camera.fx / camera.fy
        key = (camera.width, camera.height, camera.cx, camera.cy, ratio)
        rays = self._planar.get(key)
        if rays is None:
            w, h = camera.width, camera.height
            grids = {}
            for step in COARSE_STEPS:
                if min(w, h) >= 4 * step:
                    nx, ny = math.ceil((w - 0.5) / step) + 1, math.ceil((h - 0.5) / step) + 1
                    grids[step] = Grid(step, tuple(ray_planes(camera, np.arange(nx) * step - 0.5,
                                                                np.arange(ny) * step - 0.5)),
                                        tuple(ray_planes(camera, np.arange(nx - 1) * step + step / 2 - 0.5,
                                                          np.arange(ny - 1) * step + step / 2 - 0.5)),
                                        (nx * step, ny * step))
            rays = Rays(tuple(ray_planes(camera, np.arange(w), np.arange(h))), None, grids)
            self._planar[key] = rays
        return rays

    def _coarse_inverse_norm(self, grid: Grid, f: float, exact: bool) -> np.ndarray:
        """1 / |(x, y, f)| at the grid's nodes: in float64 for the default camera (kept per focal
        length; its bytes follow from it), in float32 for a view's own focal length."""
        if grid.r2 is None:  # x^2 + y^2 of the nodes, as the expression below adds them
            cxx, cyy = grid.nodes
            grid.r2 = cxx.astype(np.float64) ** 2 + cyy ** 2
            grid.r2_32 = grid.r2.astype(np.float32)
        if not exact:
            return cv2.pow(cv2.add(grid.r2_32, f * f), -0.5)
        key = (id(grid), f)
        cinv = self._cinv.get(key)
        if cinv is None:
            cinv = (1.0 / np.sqrt(grid.r2 + f ** 2)).astype(np.float32)
            if len(self._cinv) > 64:
                self._cinv.clear()
            self._cinv[key] = cinv
        return cinv

    def _general_rays(self, camera: Camera) -> Rays:
        """The camera's rays: the coarse grids are made when first tried (`_general_grid`), the
        per-pixel rays on first use (`_full_rays`)."""
        rays = self._rays.get(camera)
        if rays is None:
            rays = Rays(None, None, {})
            if not camera.all_pixels_valid():  # a fill boundary: per-pixel maps only
                rays.grids = {step: None for step in COARSE_STEPS}
            if len(self._rays) >= 16:  # per-view cameras rarely repeat: keep a few
                self._rays.pop(next(iter(self._rays)))
            self._rays[camera] = rays
        return rays

    @staticmethod
    def _general_grid(camera: Camera, rays: Rays, step: int) -> Grid | None:
        if step not in rays.grids:
            w, h = camera.width, camera.height
            grid = None
            if min(w, h) >= 4 * step:
                nx, ny = math.ceil((w - 0.5) / step) + 1, math.ceil((h - 0.5) / step) + 1
                gu, gv = np.meshgrid(np.arange(nx) * step - 0.5, np.arange(ny) * step - 0.5)
                nodes, nvalid = unit_planes(camera, gu, gv)
                mids, mvalid = unit_planes(camera, gu[:-1, :-1] + step / 2, gv[:-1, :-1] + step / 2)
                if nvalid.all() and mvalid.all():
                    grid = Grid(step, nodes, mids, (nx * step, ny * step))
            rays.grids[step] = grid
        return rays.grids[step]

    @staticmethod
    def _full_rays(camera: Camera, rays: Rays) -> Rays:
        if rays.planes is None:
            full, valid = unit_planes(camera, *np.meshgrid(np.arange(camera.width, dtype=np.float64),
                                                             np.arange(camera.height, dtype=np.float64)))
            rays.planes, rays.valid = full, (None if valid.all() else valid)
        return rays

    def rotation(self, yaw_deg, pitch_deg, roll_deg=0.0, heading_deg=0.0, pano_pitch_deg=0.0,
                 pano_roll_deg=0.0) -> np.ndarray:
        """Camera-to-panorama rotation of a view (geometry.camera_to_panorama)."""
        return geo.camera_to_panorama_one(yaw_deg, pitch_deg, roll_deg, heading_deg, pano_pitch_deg, pano_roll_deg)

    @staticmethod
    def _polar(r, xx: np.ndarray, yy: np.ndarray, zz, su: float):
        """(longitude + pi, colatitude, -d_y) in radians of the rays d = r (xx, yy, zz), zz a plane or,
        for a planar camera, the focal length.

        Longitude + pi = atan2(-d_x, -d_z) lies in [0, 2 pi), jumping only at the back meridian.
        """
        (a, b, c), (d, e, g), (h, i, j) = r  # python floats: cheaper to pass to cv2
        if isinstance(zz, np.ndarray):
            nx = cv2.scaleAdd(zz, -c, cv2.addWeighted(xx, -a, yy, -b, 0.0))
            ny = cv2.scaleAdd(zz, -g, cv2.addWeighted(xx, -d, yy, -e, 0.0))
            nz = cv2.scaleAdd(zz, -j, cv2.addWeighted(xx, -h, yy, -i, 0.0))
        else:
            f = zz
            nx = cv2.addWeighted(xx, -a, yy, -b, -c * f)
            ny = cv2.addWeighted(xx, -d, yy, -e, -g * f)
            nz = cv2.addWeighted(xx, -h, yy, -i, -j * f)
        if su <= FAST_ATAN_MAX_SCALE:
            hyp, lon = cv2.cartToPolar(nz, nx)
            colat = cv2.phase(ny, hyp)
        else:
            lon = np.arctan2(nx, nz)
            lon[lon < 0] += np.float32(2.0 * math.pi)
            hyp = cv2.magnitude(nz, nx)
            colat = np.arctan2(hyp, ny)
        return lon, colat, ny

    def sampling_map(self, rotation: np.ndarray, camera: Camera | None = None):
        """(map_x, map_y): float32 cv2.remap coordinates into the padded level for camera->panorama R."""
        map1, map2, _, _ = self.sampling_maps(rotation, camera)
        return map1, map2

    def sampling_maps(self, rotation: np.ndarray, camera: Camera | None = None, hfov: float | None = None):
        """(map_x, map_y, valid, level): the remap coordinates into `level`'s padded source for the
        camera-to-panorama rotation R, and the pixels with a ray (None: all of them).

        The view's centre longitude is split off (R = Ry(centre) R'), so that in the wide source
        the map of R' plus a constant offset is continuous over the whole view unless it contains
        its own back meridian. A jump there is a jump of exactly one panorama width, which the
        wrapped padding makes harmless (each pixel reads its own neighbourhood).
        When no pole is near the view, the map is computed on a coarse grid and upsampled
        bilinearly (cv2.resize); otherwise (and on the fine levels) at every pixel. A planar
        (pinhole) camera decides by a bound on the map's curvature (and, with coarse_check, also
        accepts a coarse map whose error measured at the cells' centres is under COARSE_CHECK_TOL);
        any other camera decides by that measurement alone.
        """
        if camera is None or (camera is self.camera and (hfov is None or hfov == self._hfov_seen)):
            camera, lvl = self.camera, self._default_level  # the common case, without the lookups
        else:
            lvl = self._level_for(camera, hfov)
        su, sv = lvl.su, lvl.sv
        r = np.asarray(rotation, np.float64).tolist()
        u0 = lvl.u0
        if lvl.wide:
            centre = math.atan2(r[0][2], r[2][2])
            c, s = math.cos(centre), math.sin(centre)
            r0, r2 = r[0], r[2]
            r = [[c * r0[k] - s * r2[k] for k in range(3)], r[1], [s * r0[k] + c * r2[k] for k in range(3)]]
            u0 += centre * su
        v0 = lvl.v0
        w, h = camera.width, camera.height
        if camera.PLANAR:
            rays = self._default_rays if camera is self.camera else self._planar_rays(camera)
            f = camera.fx
            grid = rays.grids.get(STEP)
            if lvl.wide and grid is not None:
                lon, colat, ny = self._polar(r, *grid.nodes, f, su)
                lo, hi, _, _ = cv2.minMaxLoc(lon)
                cinv = self._coarse_inverse_norm(grid, f, exact=camera is self.camera)
                ylo, yhi, _, _ = cv2.minMaxLoc(cv2.multiply(ny, cinv))
                q2 = 1.0 - max(ylo * ylo, yhi * yhi)
                # interpolation error ~ STEP^2 |d2u/dx2|, which grows as 1 / (f q)^2 near a pole (q = sine
                # of a ray's angle to the polar axis); COARSE_TOL is calibrated against a float64
                # reference so the map stays within 0.1 level pixels (tests/test_perspective.py)
                qmin2 = STEP ** 2 * max(su, sv) / (COARSE_TOL * f ** 2)
                if hi - lo < math.pi and q2 > qmin2:
                    return self._coarse_maps(lon, colat, su, sv, u0, v0, grid, w, h) + (None, lvl)
                if self.coarse_check and hi - lo < math.pi:
                    maps = self._measured_maps(r, rays, f, lvl, u0, w, h, first=(lon, colat))
                    if maps is not None:
                        return maps + (None, lvl)
            lon, colat, _ = self._polar(r, *rays.planes, f, su)
            return (cv2.addWeighted(lon, su, lon, 0.0, u0), cv2.addWeighted(colat, sv, colat, 0.0, v0), None, lvl)
        rays = self._general_rays(camera)
        if lvl.wide:
            maps = self._measured_maps(r, rays, None, lvl, u0, w, h, camera=camera)
            if maps is not None:
                return maps + (None, lvl)
        rays = self._full_rays(camera, rays)
        lon, colat, _ = self._polar(r, *rays.planes, su)
        return (cv2.addWeighted(lon, su, lon, 0.0, u0), cv2.addWeighted(colat, sv, colat, 0.0, v0), rays.valid, lvl)

    def _measured_maps(self, r, rays: Rays, f, lvl: _Level, u0: float, w: int, h: int, first=None,
                       camera: Camera | None = None):
        """The coarse map on the first grid of COARSE_STEPS whose error, measured at its cells'
        centres, is under COARSE_CHECK_TOL level pixels (and that does not cross the view's back
        meridian); None if none is. The error shrinks with the step squared, so a finer grid is
        tried only when it can pass. `first`: the first grid's (lon, colat), when already made; a
        non-planar `camera`'s grids are made as they are tried."""
        extra = () if f is None else (f,)
        for i, step in enumerate(COARSE_STEPS):
            grid = rays.grids.get(step) if camera is None else self._general_grid(camera, rays, step)
            if grid is None:
                continue
            if i == 0 and first is not None:
                lon, colat = first
            else:
                lon, colat, _ = self._polar(r, *grid.nodes, *extra, lvl.su)
                lo, hi, _, _ = cv2.minMaxLoc(lon)
                if hi - lo >= math.pi:
                    return None
            mlon, mcolat, _ = self._polar(r, *grid.mids, *extra, lvl.su)
            err = max(centre_error(lon, mlon) * lvl.su, centre_error(colat, mcolat) * lvl.sv)
            if err < COARSE_CHECK_TOL:
                return self._coarse_maps(lon, colat, lvl.su, lvl.sv, u0, lvl.v0, grid, w, h)
            nxt = COARSE_STEPS[i + 1] if i + 1 < len(COARSE_STEPS) else None
            if nxt is None or err * (nxt / step) ** 2 >= 0.75 * COARSE_CHECK_TOL:
                return None
        return None

    def _coarse_maps(self, lon, colat, su, sv, u0, v0, grid: Grid, w, h):
        self.coarse_views += 1
        o = grid.step // 2
        rows, cols = slice(o, o + h), slice(o, o + w)
        # two single-channel maps remap faster than one two-channel map
        return (cv2.resize(cv2.addWeighted(lon, su, lon, 0.0, u0), grid.size)[rows, cols],
                cv2.resize(cv2.addWeighted(colat, sv, colat, 0.0, v0), grid.size)[rows, cols])

    def render(self, yaw_deg, pitch_deg, roll_deg=0.0, *, heading_deg=0.0, pano_pitch_deg=0.0,
               pano_roll_deg=0.0, camera: Camera | None = None, hfov_deg: float | None = None) -> np.ndarray:
        """The view's crop (camera.height, camera.width[, channels]); pixels without a ray (outside
        the camera's valid field) are FILL. hfov_deg: the camera's horizontal fov if the caller has it
        (it picks the pyramid level; computed from the camera otherwise)."""
        r = self.rotation(yaw_deg, pitch_deg, roll_deg, heading_deg, pano_pitch_deg, pano_roll_deg)
        map1, map2, valid, lvl = self.sampling_maps(r, camera, hfov_deg)
        out = cv2.remap(lvl.src, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if valid is not None:
            out[~valid] = FILL
        if self._to_bgr:
            return cv2.cvtColor(out, cv2.COLOR_BGRA2BGR)
        if out.ndim == 2 and self._channels:
            return out[:, :, None]
        return out


def camera_hfov(camera: Camera, nominal: float | None = None) -> float:
    """The camera's horizontal fov in degrees (for the pyramid level): `nominal` when the caller
    knows it exactly (the drawn fov), else computed from the lens."""
    return float(nominal) if nominal is not None else camera.hfov_deg


def e2p(equi, yaw_deg, pitch_deg, roll_deg=0.0, fov_deg=90.0, width=256, height=256,
        camera: Camera | None = None) -> np.ndarray:
    """One crop (height, width) of a panorama; for many views of one panorama use PanoramaSampler."""
    return PanoramaSampler(equi, width, height, fov_deg, camera=camera).render(yaw_deg, pitch_deg, roll_deg)
