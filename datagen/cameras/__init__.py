"""Lens models: pixel <-> unit ray, both directions, vectorised, float64 (numpy in, numpy out).

Every model here is radially symmetric about the principal point. A pixel (u, v) in OpenCV's index
convention (pixel (i, j)'s centre at (i, j), as in `geometry.intrinsics`) has normalised image
coordinates x = (u - cx) / fx, y = (v - cy) / fy; at radius r = hypot(x, y) it sees the ray at
incidence angle theta from the optical axis (+z) with the same azimuth:

    ray = (sin theta * x / r, sin theta * y / r, cos theta)      (OpenCV camera axes: x right, y down)

A model is its radial profile r = radius(theta) (increasing from radius(0) = 0 with slope 1) and its
inverse theta(r), both on the model's valid field theta < theta_max (r < r_max = radius(theta_max)):

    pinhole   r = tan theta                                          theta < 90 deg
    radial    r = t (1 + k1 t^2 + k2 t^4), t = tan theta (Brown)     theta < 90 deg, before the fold dr/dt = 0
    division  tan theta = r / (1 + k1 r^2) (Fitzgibbon, one param)    k1 <= 0: theta < 180 deg; k1 > 0: r < 1/sqrt(k1)
    kb        r = theta (1 + k1 th^2 + k2 th^4 + k3 th^6 + k4 th^8)  theta < 180 deg, before the fold (Kannala-Brandt,
                                                                     OpenCV's fisheye model)
    ucm       r = sin theta / (xi + cos theta) (unified, Mei/Geyer)   xi <= 1: theta < acos(-xi); xi > 1: theta <
                                                                     acos(-1/xi), r < 1/sqrt(xi^2 - 1)

Where a direction has no closed form (radial: pixel -> ray; kb: pixel -> ray) it is solved by
Newton's method (`solve_monotone`, bound and parameters per element): four plain steps from a
first-order guess, then, for whatever they leave unconverged, a safeguarded iteration (Newton
steps kept inside a bracket that shrinks with the residual's sign, bisection whenever a step would
leave it). The profile is increasing on
the valid field, so it converges for every r in [0, r_max) to ~1e-15 relative.
Outside the valid field the result is invalid: `valid` False and the ray (or pixel) NaN. The
renderer fills such pixels with 0 (black). `division` ray -> pixel is the closed-form root of
k1 sin(theta) r^2 - cos(theta) r + sin(theta) = 0, `ucm` is closed form both ways.

Each model writes its profile once, over arrays of parameters (`radius_of`, `theta_of`, `dradius_of`,
`field_of`: theta_max, r_max and the Newton bound; `rays_of` / `pixels_of` for pixel <-> ray): a
`Camera` calls them with its own parameter tuple, `datagen.cameras.overlap` with one entry per
camera, so many cameras of one model are one array call and the two can never disagree.

A new model is one subclass: its PARAMS, `radius_of`, `theta_of`, `dradius_of`, `field_of` (and
`params_ok` / `params_problem`).
"""
from datagen.cameras.base import FOV_AXES, FOV_KINDS, Camera, solve_monotone
from datagen.cameras.models import (CAMERA_MODELS, Division, KannalaBrandt, Pinhole, Radial, Unified, camera_class,
                                    camera_from_dict)

__all__ = ["CAMERA_MODELS", "Camera", "Division", "FOV_AXES", "FOV_KINDS", "KannalaBrandt", "Pinhole", "Radial",
           "Unified", "camera_class", "camera_from_dict", "solve_monotone"]
