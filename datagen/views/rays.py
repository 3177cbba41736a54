"""A camera's rays as the renderer keeps them: float32 planes through every pixel centre and through
the nodes and cells' centres of coarse grids, and the error of a bilinearly upsampled coarse map."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from datagen.cameras import Camera


@dataclass
class Grid:
    """A camera's rays at the nodes of a coarse grid (every `step` crop pixels, at camera pixel
    step k - 1/2, so that cv2.resize's half-pixel convention puts pixel u at node coordinate
    (u + 1/2) / step exactly) and at its cells' centres (to measure the upsampled map's error)."""

    step: int
    nodes: tuple  # planes: (x, y) for a planar camera, (x, y, z) otherwise
    mids: tuple
    size: tuple  # the upsampled map's size, before the crop's rows and columns are cut out
    r2: np.ndarray | None = None  # a planar camera's x^2 + y^2 at the nodes (float64), when first needed
    r2_32: np.ndarray | None = None


@dataclass
class Rays:
    """A camera's rays (float32 planes) through every pixel centre -- (x, y) in focal units of fx for
    a planar camera (its z is the focal length, a scalar per view), unit (x, y, z) otherwise -- which
    pixels have one (None: all), and its coarse grids by step."""

    planes: tuple | None
    valid: np.ndarray | None
    grids: dict  # step -> Grid (None: none at that step)


def ray_planes(camera: Camera, cols, rows):
    """A planar camera's (x, y) planes in pixels of the focal length fx: x = u - cx, y = (v - cy) fx / fy."""
    xs = (np.asarray(cols, np.float64) - camera.cx).astype(np.float32)
    ys = np.asarray(rows, np.float64) - camera.cy
    if camera.fy != camera.fx:
        ys = ys * (camera.fx / camera.fy)
    return np.meshgrid(xs, ys.astype(np.float32))


def unit_planes(camera: Camera, u: np.ndarray, v: np.ndarray):
    """Float32 (x, y, z) planes of the camera's unit rays through pixels (u, v), and which are valid
    (invalid ones hold the optical axis, so every map value stays finite; the crop fills them)."""
    rays, valid = camera.pixel_to_ray(u, v)
    rays[~valid] = (0.0, 0.0, 1.0)
    return tuple(np.ascontiguousarray(rays[..., k], dtype=np.float32) for k in range(3)), valid


def centre_error(nodes: np.ndarray, centres: np.ndarray) -> float:
    """Largest difference between values at the cells' centres and the mean of each cell's corners
    (what bilinear upsampling puts there): a 2x2 box filter anchored at each cell's first node."""
    interp = cv2.boxFilter(nodes, -1, (2, 2), anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)[:-1, :-1]
    return cv2.minMaxLoc(cv2.absdiff(interp, centres))[1]
