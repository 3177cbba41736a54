"""An independent float64 reference renderer: the oracle the crops are checked against.

Written from the conventions stated in datagen/geometry.py's docstring, and sharing no code
with datagen (no import of it, and no matrix formulas copied from it: the camera basis is built
from what yaw, pitch and roll *mean*, not from Ry Rx Rz products):

- frames have OpenCV axes: x right, y down, z forward; a direction at longitude `lon` and
  latitude `lat` is (cos lat sin lon, -sin lat, cos lat cos lon);
- a view looks at (yaw, pitch) (yaw + = right, pitch + = up); its image x axis is horizontal
  before roll; roll + turns the image content clockwise on screen;
- a panorama's frame is placed in the world like a camera (heading, pano pitch, pano roll);
  a view's world yaw is heading + yaw, so crops are upright in the world;
- the crop is a pinhole with horizontal fov `fov`: pixel (i, j) covers [i, i+1) x [j, j+1), its
  centre at (i + 0.5, j + 0.5), the principal point at the image centre (w/2, h/2); or any lens
  (`Lens`): its definition's forward projection, inverted by bisection, its valid field found by
  scanning the projection for where it stops rising;
- equirectangular W x H: column 0's left edge is longitude -180, row 0's top edge is the zenith,
  pixel centres at +0.5; bilinear between pixel centres, wrapping in longitude, and across a
  pole onto the opposite meridian.
"""
from __future__ import annotations

import math

import numpy as np


def direction(lon_deg, lat_deg) -> np.ndarray:
    """Unit vectors (..., 3) of longitudes/latitudes, in a frame with x right, y down, z forward."""
    lon, lat = np.radians(np.asarray(lon_deg, np.float64)), np.radians(np.asarray(lat_deg, np.float64))
    return np.stack([np.cos(lat) * np.sin(lon), -np.sin(lat), np.cos(lat) * np.cos(lon)], axis=-1)


def lonlat(d: np.ndarray):
    """(lon, lat) in degrees of directions (..., 3); the inverse of `direction`."""
    d = np.asarray(d, np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return np.degrees(np.arctan2(d[..., 0], d[..., 2])), np.degrees(np.arcsin(np.clip(-d[..., 1], -1.0, 1.0)))


def camera_basis(yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """Camera-to-frame rotation: its columns are the camera's right, down and forward axes."""
    forward = direction(yaw_deg, pitch_deg)
    right0 = direction(yaw_deg + 90.0, 0.0)       # horizontal, to the right of the view
    down0 = np.cross(forward, right0)              # x cross y = z, so y = z cross x
    a = math.radians(roll_deg)
    # content turning clockwise by `roll` = the camera's axes turning the other way
    right = math.cos(a) * right0 - math.sin(a) * down0
    down = math.sin(a) * right0 + math.cos(a) * down0
    return np.stack([right, down, forward], axis=1)


def camera_to_panorama(yaw_deg, pitch_deg, roll_deg=0.0, heading_deg=0.0, pano_pitch_deg=0.0,
                       pano_roll_deg=0.0) -> np.ndarray:
    """Camera rays to panorama-frame directions for a world-upright view of a placed panorama."""
    cam_to_world = camera_basis(heading_deg + yaw_deg, pitch_deg, roll_deg)
    pano_to_world = camera_basis(heading_deg, pano_pitch_deg, pano_roll_deg)
    return pano_to_world.T @ cam_to_world


def camera_rays(width: int, height: int, fov_deg: float, centre: float = 0.5) -> np.ndarray:
    """Rays (height, width, 3) through the pixel centres (i + centre, j + centre), z = f."""
    f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    x = np.arange(width, dtype=np.float64) + centre - width / 2.0
    y = np.arange(height, dtype=np.float64) + centre - height / 2.0
    xx, yy = np.meshgrid(x, y)
    return np.stack([xx, yy, np.full_like(xx, f)], axis=-1)


# --- lens models, from their definitions (the forward projection), inverted by bisection ---

class Lens:
    """A lens model as its definition states it -- where a ray at incidence angle theta lands, at
    normalised radius `profile(theta)` (same azimuth), or, for the division model, which ray a
    normalised radius sees, `angle(r)` -- the other direction by bisection, and the valid field
    where the definition first stops rising, found by scanning it. No formula for the inverse or
    for the field is taken from datagen.

    Pixels use the continuous convention: pixel (i, j) covers [i, i+1) x [j, j+1), so its centre is
    (i + 1/2, j + 1/2) and an image-centred principal point is (w/2, h/2)."""

    def __init__(self, model: str, params=(), *, f: float, width: int, height: int, fy: float | None = None):
        self.model, self.params = model, tuple(float(p) for p in params)
        self.fx, self.fy = float(f), float(f if fy is None else fy)
        self.width, self.height = width, height
        self.px, self.py = width / 2.0, height / 2.0
        if model == "division":  # scan the definition (radius -> angle) on a log grid of radii
            grid = np.concatenate([[0.0], np.geomspace(1e-6, 1e6, 20001)])
            lo, hi = self._first_peak(self._division_angle, grid)
            self.r_max = math.inf if hi >= grid[-1] else self._peak(self._division_angle, lo, hi)
            self.theta_max = math.pi if hi >= grid[-1] else float(self._division_angle(self.r_max))
        else:
            grid = np.linspace(0.0, math.pi, 20001)
            with np.errstate(all="ignore"):
                lo, hi = self._first_peak(self.profile, grid)
            self.theta_max = math.pi if hi >= grid[-1] else self._peak(self.profile, lo, hi)
            with np.errstate(all="ignore"):
                r = float(self.profile(np.float64(self.theta_max)))
            with np.errstate(all="ignore"):
                pole = not (np.isfinite(self.profile(np.float64(hi))) and self.profile(np.float64(hi)) > 0)
            self.r_max = math.inf if pole or not np.isfinite(r) else r  # a pole: the image plane is unbounded

    @staticmethod
    def _first_peak(fn, grid):
        """The grid cell [lo, hi] in which fn first stops rising (or stops being finite)."""
        with np.errstate(all="ignore"):
            y = fn(grid)
            stop = np.flatnonzero(~np.isfinite(y[1:]) | (np.diff(y) <= 0))
        k = stop[0] if len(stop) else len(grid) - 2
        return float(grid[max(k - 1, 0)]), float(grid[min(k + 2, len(grid) - 1)])

    @staticmethod
    def _peak(fn, lo, hi):
        """Where fn peaks inside [lo, hi] (golden-section search), or where it stops being finite."""
        with np.errstate(all="ignore"):
            ok = lambda t: bool(np.isfinite(fn(np.float64(t))) and fn(np.float64(t)) > 0)  # noqa: E731
            if not ok(hi):  # a pole (tan at 90 degrees): past it the value is negative or not finite
                for _ in range(200):
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if ok(mid) else (lo, mid)
                return lo
            g = (math.sqrt(5) - 1) / 2
            for _ in range(200):
                a, b = hi - g * (hi - lo), lo + g * (hi - lo)
                lo, hi = (a, hi) if fn(np.float64(a)) < fn(np.float64(b)) else (lo, b)
            return 0.5 * (lo + hi)

    def profile(self, theta):
        """Normalised image radius of a ray at incidence angle theta (radians), from the definition."""
        th = np.asarray(theta, np.float64)
        p = self.params
        if self.model == "pinhole":
            return np.where(th < math.pi / 2, np.tan(th), np.inf)
        if self.model == "radial":  # Brown: the pinhole's point x_u, moved to x_u (1 + k1 r_u^2 + k2 r_u^4)
            t = np.where(th < math.pi / 2, np.tan(th), np.inf)
            return t + p[0] * t ** 3 + p[1] * t ** 5
        if self.model == "kb":  # Kannala-Brandt: theta_d = theta + k1 theta^3 + k2 theta^5 + ...
            return th + p[0] * th ** 3 + p[1] * th ** 5 + p[2] * th ** 7 + p[3] * th ** 9
        if self.model == "ucm":  # unified: the unit ray lifted to the sphere, projected from (0, 0, -xi)
            return np.sin(th) / (np.cos(th) + p[0])
        if self.model == "division":  # the inverse of the definition, by bisection on r in [0, r_max]
            return self._bisect(self._division_angle, th, min(self.r_max, 1e6))
        raise ValueError(self.model)

    def _division_angle(self, r):
        """The division model's definition: normalised point x_d sees the ray (x_d, 1 + k1 |x_d|^2)."""
        r = np.asarray(r, np.float64)
        return np.arctan2(r, 1.0 + self.params[0] * r * r)

    @staticmethod
    def _bisect(fn, target, top):
        target = np.asarray(target, np.float64)
        lo, hi = np.zeros_like(target), np.full_like(target, top)
        live = target > 0  # every profile has fn(0) = 0: a zero target's answer is 0
        for i in range(110):
            mid = 0.5 * (lo + hi)
            if i % 8 == 0 and not (live & (mid > lo) & (mid < hi)).any():
                break  # every bracket is down to two adjacent floats: more steps change nothing
            below = fn(mid) < target
            np.copyto(lo, mid, where=below)
            np.copyto(hi, mid, where=~below)
        return np.where(live, 0.5 * (lo + hi), 0.0)

    def angle(self, r):
        """Incidence angle of the ray seen at normalised radius r (< r_max)."""
        r = np.asarray(r, np.float64)
        if self.model == "division":
            return self._division_angle(r)
        if self.model == "pinhole":  # the textbook inverse of tan (bisection gives the same, 60x slower)
            return np.arctan(r)
        with np.errstate(all="ignore"):
            return self._bisect(self.profile, r, self.theta_max)

    def rays(self, u, v):
        """(unit rays (..., 3), valid) through continuous pixel positions (u, v); invalid ones are 0."""
        x, y = (np.asarray(u, np.float64) - self.px) / self.fx, (np.asarray(v, np.float64) - self.py) / self.fy
        r = np.hypot(x, y)
        valid = r < self.r_max * (1 - 1e-9)
        th = self.angle(np.where(valid, r, 0.0))
        az = np.arctan2(y, x)
        d = np.stack([np.sin(th) * np.cos(az), np.sin(th) * np.sin(az), np.cos(th)], axis=-1)
        return np.where(valid[..., None], d, 0.0), valid

    def pixel_rays(self, centre: float = 0.5):
        u, v = np.meshgrid(np.arange(self.width) + centre, np.arange(self.height) + centre)
        return self.rays(u, v)

    def pixel_rays_cached(self):
        if not hasattr(self, "_rays"):
            self._rays = self.pixel_rays()
        return self._rays

    def project(self, d):
        """Continuous pixel positions (u, v) and validity of camera-frame directions (..., 3)."""
        d = np.asarray(d, np.float64)
        rho = np.hypot(d[..., 0], d[..., 1])
        th = np.arctan2(rho, d[..., 2])
        valid = th < self.theta_max
        with np.errstate(all="ignore"):
            r = self.profile(np.where(valid, th, 0.0))
        az = np.arctan2(d[..., 1], d[..., 0])
        return self.px + self.fx * r * np.cos(az), self.py + self.fy * r * np.sin(az), valid


def lens_for_fov(model: str, params, width: int, height: int, fov_deg: float, axis: str = "horizontal") -> Lens:
    """The lens whose image spans fov_deg across the width (horizontal), height (vertical) or the longer
    side (long), edge to edge through the centre, with square pixels."""
    side = {"horizontal": width, "vertical": height, "long": max(width, height)}[axis]
    unit = Lens(model, params, f=1.0, width=width, height=height)
    f = (side / 2.0) / float(unit.profile(math.radians(fov_deg) / 2.0))
    return Lens(model, params, f=f, width=width, height=height)


def render_lens(equi: np.ndarray, lens: Lens, yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0, *,
                heading_deg: float = 0.0, pano_pitch_deg: float = 0.0, pano_roll_deg: float = 0.0,
                level_width: int | None = None, fill: float = 0.0) -> np.ndarray:
    """A crop through any lens, float64; pixels outside the lens's valid field are `fill`."""
    img = np.asarray(equi, np.float64) if level_width is None else box_reduce(equi, level_width)
    r = camera_to_panorama(yaw_deg, pitch_deg, roll_deg, heading_deg, pano_pitch_deg, pano_roll_deg)
    rays, valid = lens.pixel_rays_cached()
    out = sample_equirect(img, *lonlat(np.where(valid[..., None], rays, (0.0, 0.0, 1.0)) @ r.T))
    out[~valid] = fill
    return out


def project(d_cam: np.ndarray, width: int, height: int, fov_deg: float):
    """Camera-frame directions to continuous pixel coordinates (pixel i spans [i, i + 1))."""
    f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    d = np.asarray(d_cam, np.float64)
    return f * d[..., 0] / d[..., 2] + width / 2.0, f * d[..., 1] / d[..., 2] + height / 2.0


def box_reduce(equi: np.ndarray, width: int) -> np.ndarray:
    """Mean over whole blocks of pixels, down to `width` columns (a power-of-two pyramid level)."""
    img = np.asarray(equi, np.float64)
    k = img.shape[1] // width
    assert k * width == img.shape[1] and img.shape[0] % k == 0, (img.shape, width)
    h, w = img.shape[0] // k, width
    return img.reshape(h, k, w, k, *img.shape[2:]).mean(axis=(1, 3))


def sample_equirect(equi: np.ndarray, lon_deg, lat_deg) -> np.ndarray:
    """Bilinear samples of a float panorama at (lon, lat), continuous over the seam and the poles."""
    img = np.asarray(equi, np.float64)
    h, w = img.shape[:2]
    u = (np.asarray(lon_deg) + 180.0) / 360.0 * w - 0.5  # index coordinates: centres at integers
    v = (90.0 - np.asarray(lat_deg)) / 180.0 * h - 0.5
    u0, v0 = np.floor(u), np.floor(v)
    fu, fv = u - u0, v - v0
    u0, v0 = u0.astype(np.int64), v0.astype(np.int64)

    def tap(r, c):
        # above row 0 (below row h-1) the sphere continues on the meridian half a turn away
        over = (r < 0) | (r >= h)
        r = np.where(r < 0, -1 - r, np.where(r >= h, 2 * h - 1 - r, r))
        c = np.where(over, c + w // 2, c) % w
        return img[r, c]

    if img.ndim == 3:
        fu, fv = fu[..., None], fv[..., None]
    top = tap(v0, u0) * (1 - fu) + tap(v0, u0 + 1) * fu
    bottom = tap(v0 + 1, u0) * (1 - fu) + tap(v0 + 1, u0 + 1) * fu
    return top * (1 - fv) + bottom * fv


def render(equi: np.ndarray, yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0, *, width: int = 256,
           height: int = 256, fov_deg: float = 90.0, heading_deg: float = 0.0, pano_pitch_deg: float = 0.0,
           pano_roll_deg: float = 0.0, level_width: int | None = None, centre: float = 0.5) -> np.ndarray:
    """The crop, float64, from the panorama (box-reduced to `level_width` columns first if given).

    `centre` moves the pixel centres (0.5 is right): tests use it to make a known sub-pixel shift."""
    img = np.asarray(equi, np.float64) if level_width is None else box_reduce(equi, level_width)
    r = camera_to_panorama(yaw_deg, pitch_deg, roll_deg, heading_deg, pano_pitch_deg, pano_roll_deg)
    rays = camera_rays(width, height, fov_deg, centre) @ r.T
    return sample_equirect(img, *lonlat(rays))


# --- comparison measures ---

def psnr(a: np.ndarray, b: np.ndarray, peak: float = 255.0) -> float:
    mse = float(((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2).mean())
    return math.inf if mse == 0 else 10.0 * math.log10(peak ** 2 / mse)


def grey(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img, np.float64)
    return img.mean(axis=-1) if img.ndim == 3 else img


def registration(a: np.ndarray, b: np.ndarray, max_freq: float = 0.25) -> tuple[float, float]:
    """Sub-pixel shift (dx, dy) of image b against image a (b(x) = a(x - d)).

    Cross-correlation of the Hann-windowed grey images, kept below `max_freq` cycles per pixel
    (bilinear resampling bends the phase of the finer frequencies, which would under-read a
    geometric shift), its peak refined by Fourier upsampling (a matrix DFT around the peak,
    Guizar-Sicairos et al. 2008) to 1e-3 px. Not whitened like phase correlation: on smooth
    content that would weigh rounding noise as much as the picture.
    """
    ga, gb = grey(a), grey(b)
    h, w = ga.shape
    win = np.outer(np.hanning(h), np.hanning(w))
    fa, fb = np.fft.fft2((ga - ga.mean()) * win), np.fft.fft2((gb - gb.mean()) * win)
    ky, kx = np.fft.fftfreq(h), np.fft.fftfreq(w)
    rows, cols = np.abs(ky) <= max_freq, np.abs(kx) <= max_freq
    cross = np.where(rows[:, None] & cols[None, :], fb * np.conj(fa), 0.0)
    corr = np.fft.ifft2(cross).real
    py, px = np.unravel_index(np.argmax(corr), corr.shape)
    y, x = float((py + h // 2) % h - h // 2), float((px + w // 2) % w - w // 2)  # signed integer peak
    band, ky, kx = cross[rows][:, cols], ky[rows], kx[cols]  # the DFT only needs the kept band
    for step, reach in ((0.02, 0.6), (0.001, 0.02)):  # coarse, then fine
        offs = np.arange(-reach, reach + step / 2, step)
        ey = np.exp(2j * np.pi * np.outer(y + offs, ky))  # (n, rows)
        ex = np.exp(2j * np.pi * np.outer(kx, x + offs))  # (cols, n)
        fine = np.einsum("ij,jk->ik", np.einsum("ij,jk->ik", ey, band), ex).real  # tiny: no BLAS threads
        iy, ix = np.unravel_index(np.argmax(fine), fine.shape)
        y, x = y + offs[iy], x + offs[ix]
    return float(x), float(y)


# ---- test panoramas and views (pure numpy, from the conventions) --------------------------------

def pixel_centres(width: int):
    """(lon, lat) grids of an equirectangular panorama's pixel centres, from the stated convention."""
    lon = (np.arange(width) + 0.5) / width * 360.0 - 180.0
    lat = 90.0 - (np.arange(width // 2) + 0.5) / (width // 2) * 180.0
    return np.meshgrid(lon, lat)


def direction_panorama(width: int) -> np.ndarray:
    """A float32 panorama whose pixels hold their own unit direction (x, y, z).

    Bilinear interpolation of these between pixel centres is the direction at the sampled point
    to ~1e-5 rad, and across a pole the padding's opposite-meridian rows continue it exactly, so a
    crop of it shows, per pixel, where the renderer really sampled: the map, the padding and the
    remap together, with no knowledge of the sampler's internal offsets.
    """
    return direction(*pixel_centres(width)).astype(np.float32)


def random_views(n: int, seed: int):
    """(yaw, pitch, roll), (heading, pano pitch, pano roll): every third near a pole, every other
    one rolled, every fourth from a turned and tilted panorama."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        view = (rng.uniform(-180, 180), rng.uniform(-90, 90) if i % 3 == 0 else rng.uniform(-30, 30),
                rng.uniform(-180, 180) if i % 2 else 0.0)
        pano = (rng.uniform(-180, 180), rng.uniform(-20, 20), rng.uniform(-20, 20)) if i % 4 == 1 else (0.0, 0.0, 0.0)
        yield view, pano


def sampled_direction_error_px(sampler, view, pano) -> float:
    """Largest angle, in level pixels, between where a crop of `direction_panorama` sampled and
    the reference renderer's ray through the same pixel."""
    got = sampler.render(*view, heading_deg=pano[0], pano_pitch_deg=pano[1], pano_roll_deg=pano[2])
    got = got.astype(np.float64)
    want = camera_rays(sampler.width, sampler.height, sampler.fov_deg) @ camera_to_panorama(*view, *pano).T
    ang = np.arctan2(np.linalg.norm(np.cross(got, want), axis=-1), (got * want).sum(-1))  # exact for small angles
    return float(ang.max() * sampler.level_shape[1] / (2 * np.pi))


def textured_panorama(width: int = 1024, seed: int = 0) -> np.ndarray:
    """Band-limited random texture (24 spherical waves per channel, periods of ~8 to 50 pixels):
    continuous over the seam and the poles, and detailed enough to register to 1e-3 px."""
    rng = np.random.default_rng(seed)
    d = direction(*pixel_centres(width)).astype(np.float32)
    chans = []
    for _ in range(3):
        k = rng.normal(size=(24, 3))
        k *= rng.uniform(20, 120, (24, 1)) / np.linalg.norm(k, axis=1, keepdims=True)
        ph = rng.uniform(0, 2 * np.pi, 24)
        chans.append(np.sin(d @ k.T.astype(np.float32) + ph.astype(np.float32)).sum(-1, dtype=np.float64))
    img = np.dstack(chans)
    return np.round((img - img.min()) / (img.max() - img.min()) * 255).astype(np.uint8)
