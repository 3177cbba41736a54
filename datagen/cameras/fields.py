"""Perspective Fields (Jin et al., CVPR 2023) of a camera and its gravity: per pixel, the up vector
(the unit 2-D direction in the image in which the world's up direction moves that pixel's point)
and the latitude (the angle of that pixel's ray above the horizon). Pure functions, float64.

Conventions: pixels in the index convention of `datagen.cameras` (pixel (i, j)'s centre at (i, j));
image axes u right, v down, so a level camera's up vector is (0, -1) everywhere; gravity is the
world's down direction in camera coordinates (`geometry.gravity_in_camera`, views.parquet
`gravity`), up its negative; latitude in radians, + above the horizon.

The up vector is J(d) e normalised: e the world's up made tangent to the sphere at the pixel's
unit ray d (up - (up . d) d: moving along the ray itself does not move the pixel), J the lens's
Jacobian at d. Every lens here is radially symmetric, so J splits into the radial and azimuthal
directions of the sphere (incidence angle theta, azimuth phi): a tangent with components e_theta,
e_phi moves the normalised image point by

    dradius(theta) e_theta (cos phi, sin phi) + (radius(theta) / sin theta) e_phi (-sin phi, cos phi)

and the pixel by that times (fx, fy). Both fields are NaN outside the lens's valid field (`valid`
False); the up vector also where the pixel's ray is the vertical itself (no direction there).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from datagen import DatagenError
from datagen.cameras.base import Camera

FIELDS = ("up", "latitude")
_TINY = 1e-12  # |e| below this: the ray is the vertical itself


class PerspectiveFields(NamedTuple):
    up: np.ndarray  # (..., 2) unit vectors (du, dv) in pixels, NaN where not valid
    latitude: np.ndarray  # (...) radians, NaN where not valid
    valid: np.ndarray  # (...) bool: the pixel has a ray (the lens's valid field)


def up_direction(gravity) -> np.ndarray:
    """The world's up direction in camera coordinates (unit) from gravity (world down, any length > 0)."""
    g = np.asarray(gravity, np.float64)
    if g.shape != (3,) or not np.isfinite(g).all():
        raise DatagenError(f"gravity {np.asarray(gravity).tolist()!r}: expected 3 finite numbers")
    n = float(np.linalg.norm(g))
    if not n > 0:
        raise DatagenError("gravity (0, 0, 0) has no direction")
    return -g / n


def perspective_fields(camera: Camera, gravity, u=None, v=None) -> PerspectiveFields:
    """The up vector and latitude of `camera` at pixels (u, v) (index coordinates; default every
    pixel centre, arrays of shape (height, width)), for `gravity` in camera coordinates."""
    if u is None and v is None:
        u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    up = up_direction(gravity)
    d, valid = camera.pixel_to_ray(u, v)
    along = d @ up
    latitude = np.arcsin(np.clip(along, -1.0, 1.0))
    e = up - along[..., None] * d  # the up direction, tangent to the sphere at d
    X, Y, Z = d[..., 0], d[..., 1], d[..., 2]
    rho = np.hypot(X, Y)  # = sin theta (d is unit)
    theta = np.arctan2(rho, Z)
    on_axis = ~(rho > 1e-9)  # (and NaN rays): the lens is locally (x, y) -> (x, y) there
    with np.errstate(divide="ignore", invalid="ignore"):
        cp, sp = np.where(on_axis, 1.0, X / rho), np.where(on_axis, 0.0, Y / rho)
        ct = np.cos(theta)
        e_theta = (e[..., 0] * cp + e[..., 1] * sp) * ct - e[..., 2] * rho
        e_phi = -e[..., 0] * sp + e[..., 1] * cp
        t = np.where(valid, theta, 0.0)
        radial = camera.dradius(t) * e_theta
        azimuthal = np.where(on_axis, 1.0, camera.radius(t) / rho) * e_phi
    dx = np.where(on_axis, e[..., 0], radial * cp - azimuthal * sp)
    dy = np.where(on_axis, e[..., 1], radial * sp + azimuthal * cp)
    du, dv = camera.fx * dx, camera.fy * dy
    norm = np.hypot(du, dv)
    defined = valid & (np.linalg.norm(e, axis=-1) > _TINY) & (norm > 0) & np.isfinite(norm)
    with np.errstate(divide="ignore", invalid="ignore"):
        field = np.stack([du / norm, dv / norm], axis=-1)
    field[~defined] = np.nan
    latitude = np.where(valid, latitude, np.nan)
    return PerspectiveFields(field, latitude, valid)
