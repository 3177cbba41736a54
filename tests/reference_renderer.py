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
  centre at (i + 0.5, j + 0.5), the principal point at the image centre (w/2, h/2);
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
