"""The lens models: each is its radial profile (`radius_of`, `theta_of`, `dradius_of`) and its valid
field (`field_of`), written over arrays of parameters (see `Camera`); see `datagen.cameras` for the
formulas and fields."""
from __future__ import annotations

import math

import numpy as np

from datagen import DatagenError
from datagen.cameras.base import Camera, solve_monotone


class Pinhole(Camera):
    model = "pinhole"
    PLANAR = True

    @classmethod
    def radius_of(cls, p, theta):
        return np.tan(theta)

    @classmethod
    def theta_of(cls, p, r, bound):
        return np.arctan(r)

    @classmethod
    def dradius_of(cls, p, theta):
        c = np.cos(theta)
        return 1.0 / (c * c)

    @classmethod
    def field_of(cls, p):
        return np.float64(math.pi / 2), np.float64(math.inf), np.float64(math.inf)


def _radial_g(t, k1, k2):
    t2 = t * t
    return t * (1.0 + t2 * (k1 + k2 * t2))


def _radial_dg(t, k1, k2):
    t2 = t * t
    return 1.0 + t2 * (3.0 * k1 + 5.0 * k2 * t2)


class Radial(Camera):
    """Brown's radial distortion on the pinhole's image plane: r = t (1 + k1 t^2 + k2 t^4), t = tan theta."""
    model = "radial"
    PARAMS = ("k1", "k2")

    @classmethod
    def radius_of(cls, p, theta):
        return _radial_g(np.tan(theta), *p)

    @classmethod
    def dradius_of(cls, p, theta):
        t = np.tan(theta)
        return _radial_dg(t, *p) * (1.0 + t * t)

    @classmethod
    def theta_of(cls, p, r, bound):
        """bound: t_max, the fold."""
        k1, k2 = p
        r = np.asarray(r, np.float64)
        guess = np.clip(r * (1.0 - r * r * (k1 + (k2 - 3.0 * k1 * k1) * r * r)), 0.0, bound)  # Drap's inverse
        return np.arctan(solve_monotone(_radial_g, _radial_dg, r, bound, guess, (k1, k2)))

    @classmethod
    def field_of(cls, p):
        """The fold t_max: the smallest t > 0 where dr/dt = 1 + 3 k1 t^2 + 5 k2 t^4 = 0 (inf if none)."""
        k1, k2 = (np.asarray(x, np.float64) for x in p)
        t = first_positive_root_sqrt([5.0 * k2, 3.0 * k1, np.ones_like(k1)])
        finite = np.isfinite(t)
        with np.errstate(invalid="ignore", over="ignore"):
            return (np.where(finite, np.arctan(t), math.pi / 2), np.where(finite, _radial_g(t, k1, k2), np.inf), t)


class Division(Camera):
    """Fitzgibbon's one-parameter division model: the ray through normalised (x, y) is (x, y, 1 + k1 r^2)."""
    model = "division"
    PARAMS = ("k1",)

    @classmethod
    def radius_of(cls, p, theta):
        (k,) = p
        s, c = np.sin(theta), np.cos(theta)
        with np.errstate(invalid="ignore"):
            return 2.0 * s / (c + np.sqrt(c * c - 4.0 * k * s * s))  # the root on the near branch

    @classmethod
    def theta_of(cls, p, r, bound):
        (k,) = p
        return np.arctan2(r, 1.0 + k * r * r)

    @classmethod
    def dradius_of(cls, p, theta):
        # 1 / (d theta / d r) of theta = atan2(r, 1 + k r^2)
        (k,) = p
        r = cls.radius_of(p, theta)
        q = 1.0 + k * r * r
        with np.errstate(divide="ignore", invalid="ignore"):
            return (q * q + r * r) / (1.0 - k * r * r)

    @classmethod
    def field_of(cls, p):
        k = np.asarray(p[0], np.float64)
        pos = k > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.sqrt(np.where(pos, k, 1.0))
            return np.where(pos, np.arctan(0.5 / s), math.pi), np.where(pos, 1.0 / s, np.inf), np.full(k.shape, np.inf)


def _kb_g(th, k1, k2, k3, k4):
    t2 = th * th
    return th * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


def _kb_dg(th, k1, k2, k3, k4):
    t2 = th * th
    return 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))


class KannalaBrandt(Camera):
    """Kannala-Brandt (OpenCV's fisheye): r = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)."""
    model = "kb"
    PARAMS = ("k1", "k2", "k3", "k4")

    @classmethod
    def radius_of(cls, p, theta):
        return _kb_g(theta, *p)

    @classmethod
    def dradius_of(cls, p, theta):
        return _kb_dg(theta, *p)

    @classmethod
    def theta_of(cls, p, r, bound):
        """bound: theta_max."""
        return solve_monotone(_kb_g, _kb_dg, r, bound, args=tuple(p))

    @classmethod
    def field_of(cls, p):
        """theta_max: the fold (the smallest theta > 0 where dr/dtheta = 0), at most 180 degrees."""
        k1, k2, k3, k4 = (np.asarray(x, np.float64) for x in p)
        th = np.minimum(math.pi, first_positive_root_sqrt([9.0 * k4, 7.0 * k3, 5.0 * k2, 3.0 * k1,
                                                           np.ones_like(k1)]))
        return th, cls._r_max_of(p, th), th


class Unified(Camera):
    """The unified camera model (Mei, Geyer): the ray is projected from a point xi behind the centre."""
    model = "ucm"
    PARAMS = ("xi",)

    @classmethod
    def params_ok(cls, p):
        return np.asarray(p[0]) >= 0

    @classmethod
    def params_problem(cls, params):
        return f"xi must be >= 0, got {params[0]:g}"

    @classmethod
    def radius_of(cls, p, theta):
        (xi,) = p
        return np.sin(theta) / (xi + np.cos(theta))

    @classmethod
    def dradius_of(cls, p, theta):
        (xi,) = p
        c = np.cos(theta)
        return (1.0 + xi * c) / ((xi + c) ** 2)

    @classmethod
    def theta_of(cls, p, r, bound):
        (xi,) = p
        r2 = r * r
        with np.errstate(invalid="ignore"):
            eta = (xi + np.sqrt(1.0 + (1.0 - xi * xi) * r2)) / (1.0 + r2)
        return np.arctan2(eta * r, eta - xi)

    @classmethod
    def field_of(cls, p):
        xi = np.asarray(p[0], np.float64)
        big = xi > 1.0
        with np.errstate(divide="ignore", invalid="ignore"):
            return (np.where(big, np.arccos(-1.0 / np.where(big, xi, 1.0)), np.arccos(-np.minimum(xi, 1.0))),
                    np.where(big, 1.0 / np.sqrt(np.where(big, xi * xi - 1.0, 1.0)), np.inf), np.full(xi.shape, np.inf))


def first_positive_root_sqrt(coeffs) -> np.ndarray:
    """sqrt of the smallest positive real root s of the polynomial (highest power first) in s = x^2,
    inf where it has none; each coefficient an array (they broadcast): one polynomial per element.
    The roots are np.roots' (the companion matrix's eigenvalues, leading zeros trimmed), solved for
    all polynomials of one degree at once, and for each distinct one once (one polynomial: np.roots)."""
    c = np.stack(np.broadcast_arrays(*(np.asarray(x, np.float64) for x in coeffs)), axis=-1)
    shape, n = c.shape[:-1], c.shape[-1]
    if c.ndim == 1:  # one camera's: np.roots itself (the same companion matrix; ~3x less overhead)
        p = np.trim_zeros(c, "f")
        roots = np.roots(p) if len(p) > 1 else np.zeros(0)
        real = roots[np.abs(roots.imag) <= 1e-12 * np.maximum(1.0, np.abs(roots.real))].real
        pos = real[real > 0]
        return np.sqrt(pos.min()) if len(pos) else np.float64(np.inf)
    rows, inverse = np.unique(c.reshape(-1, n), axis=0, return_inverse=True)
    lead = np.argmax(rows != 0, axis=1)  # leading zeros (a row of zeros: none needed, degree 0)
    lead = np.where((rows != 0).any(axis=1), lead, n - 1)
    out = np.full(len(rows), np.inf)
    for z in np.unique(lead):
        deg = n - 1 - int(z)
        if deg < 1:
            continue
        sel = np.flatnonzero(lead == z)
        p = rows[sel, z:]
        comp = np.zeros((len(sel), deg, deg))
        comp[:, 0, :] = -p[:, 1:] / p[:, :1]
        if deg > 1:
            comp[:, np.arange(1, deg), np.arange(deg - 1)] = 1.0
        roots = np.linalg.eigvals(comp)
        real = np.abs(roots.imag) <= 1e-12 * np.maximum(1.0, np.abs(roots.real))
        s = np.where(real & (roots.real > 0), roots.real, np.inf).min(axis=1)
        out[sel] = np.sqrt(s)
    return out[inverse.ravel()].reshape(shape)


CAMERA_MODELS: dict[str, type[Camera]] = {c.model: c for c in (Pinhole, Radial, Division, KannalaBrandt, Unified)}


def camera_class(model: str) -> type[Camera]:
    try:
        return CAMERA_MODELS[model]
    except KeyError:
        raise DatagenError(f"camera model {model!r}: use {', '.join(CAMERA_MODELS)}") from None


def camera_from_dict(d: dict) -> Camera:
    """The camera of a manifest row (the fields `Camera.to_dict` writes, plus width and height)."""
    cls = camera_class(d["camera_model"])
    return cls(d["width"], d["height"], d["fx"], d["fy"], d["cx"], d["cy"], tuple(d.get("camera_params") or ()))
