"""The lens models: each is its radial profile (`radius`, `theta`) and its valid field (`theta_max`);
see `datagen.cameras` for the formulas and fields."""
from __future__ import annotations

import math
from functools import cached_property

import numpy as np

from datagen import DatagenError
from datagen.cameras.base import Camera, solve_monotone


class Pinhole(Camera):
    model = "pinhole"
    PLANAR = True

    def radius(self, theta):
        return np.tan(theta)

    def theta(self, r):
        return np.arctan(r)

    def dradius(self, theta):
        c = np.cos(theta)
        return 1.0 / (c * c)

    @property
    def theta_max(self) -> float:
        return math.pi / 2

    @property
    def r_max(self) -> float:
        return math.inf


class Radial(Camera):
    """Brown's radial distortion on the pinhole's image plane: r = t (1 + k1 t^2 + k2 t^4), t = tan theta."""
    model = "radial"
    PARAMS = ("k1", "k2")

    def _g(self, t):
        k1, k2 = self.params
        t2 = t * t
        return t * (1.0 + t2 * (k1 + k2 * t2))

    def _dg(self, t):
        k1, k2 = self.params
        t2 = t * t
        return 1.0 + t2 * (3.0 * k1 + 5.0 * k2 * t2)

    @cached_property
    def t_max(self) -> float:
        """The fold: the smallest t > 0 where dr/dt = 1 + 3 k1 t^2 + 5 k2 t^4 = 0 (inf if none)."""
        k1, k2 = self.params
        return _first_positive_root_sqrt([5.0 * k2, 3.0 * k1, 1.0])

    def radius(self, theta):
        return self._g(np.tan(theta))

    def dradius(self, theta):
        t = np.tan(theta)
        return self._dg(t) * (1.0 + t * t)

    def theta(self, r):
        k1, k2 = self.params
        r = np.asarray(r, np.float64)
        guess = np.clip(r * (1.0 - r * r * (k1 + (k2 - 3.0 * k1 * k1) * r * r)), 0.0, self.t_max)  # Drap's inverse
        return np.arctan(solve_monotone(self._g, self._dg, r, self.t_max, guess))

    @property
    def theta_max(self) -> float:
        return math.atan(self.t_max) if math.isfinite(self.t_max) else math.pi / 2

    @property
    def r_max(self) -> float:
        t = self.t_max
        return float(self._g(t)) if math.isfinite(t) else math.inf


class Division(Camera):
    """Fitzgibbon's one-parameter division model: the ray through normalised (x, y) is (x, y, 1 + k1 r^2)."""
    model = "division"
    PARAMS = ("k1",)

    def radius(self, theta):
        (k,) = self.params
        s, c = np.sin(theta), np.cos(theta)
        with np.errstate(invalid="ignore"):
            return 2.0 * s / (c + np.sqrt(c * c - 4.0 * k * s * s))  # the root on the near branch

    def theta(self, r):
        (k,) = self.params
        return np.arctan2(r, 1.0 + k * r * r)

    def dradius(self, theta):
        # 1 / (d theta / d r) of theta = atan2(r, 1 + k r^2)
        (k,) = self.params
        r = self.radius(theta)
        q = 1.0 + k * r * r
        with np.errstate(divide="ignore", invalid="ignore"):
            return (q * q + r * r) / (1.0 - k * r * r)

    @property
    def theta_max(self) -> float:
        (k,) = self.params
        return math.atan(0.5 / math.sqrt(k)) if k > 0 else math.pi

    @property
    def r_max(self) -> float:
        (k,) = self.params
        return 1.0 / math.sqrt(k) if k > 0 else math.inf


class KannalaBrandt(Camera):
    """Kannala-Brandt (OpenCV's fisheye): r = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)."""
    model = "kb"
    PARAMS = ("k1", "k2", "k3", "k4")

    def _g(self, th):
        k1, k2, k3, k4 = self.params
        t2 = th * th
        return th * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def _dg(self, th):
        k1, k2, k3, k4 = self.params
        t2 = th * th
        return 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))

    @cached_property
    def theta_max(self) -> float:
        k1, k2, k3, k4 = self.params
        return min(math.pi, _first_positive_root_sqrt([9.0 * k4, 7.0 * k3, 5.0 * k2, 3.0 * k1, 1.0]))

    def radius(self, theta):
        return self._g(theta)

    def dradius(self, theta):
        return self._dg(theta)

    def theta(self, r):
        return solve_monotone(self._g, self._dg, r, self.theta_max)


class Unified(Camera):
    """The unified camera model (Mei, Geyer): the ray is projected from a point xi behind the centre."""
    model = "ucm"
    PARAMS = ("xi",)

    def check_params(self) -> None:
        if self.params[0] < 0:
            raise DatagenError(f"ucm camera: xi must be >= 0, got {self.params[0]:g}")

    def radius(self, theta):
        (xi,) = self.params
        return np.sin(theta) / (xi + np.cos(theta))

    def dradius(self, theta):
        (xi,) = self.params
        c = np.cos(theta)
        return (1.0 + xi * c) / ((xi + c) ** 2)

    def theta(self, r):
        (xi,) = self.params
        r2 = r * r
        with np.errstate(invalid="ignore"):
            eta = (xi + np.sqrt(1.0 + (1.0 - xi * xi) * r2)) / (1.0 + r2)
        return np.arctan2(eta * r, eta - xi)

    @property
    def theta_max(self) -> float:
        (xi,) = self.params
        return math.acos(-xi) if xi <= 1.0 else math.acos(-1.0 / xi)

    @property
    def r_max(self) -> float:
        (xi,) = self.params
        return 1.0 / math.sqrt(xi * xi - 1.0) if xi > 1.0 else math.inf


def _first_positive_root_sqrt(coeffs) -> float:
    """sqrt of the smallest positive real root s of the polynomial (highest power first) in s = x^2;
    inf when it has none."""
    c = np.trim_zeros(np.asarray(coeffs, np.float64), "f")
    if len(c) <= 1:
        return math.inf
    roots = np.roots(c)
    real = roots[np.abs(roots.imag) <= 1e-12 * np.maximum(1.0, np.abs(roots.real))].real
    pos = real[real > 0]
    return math.sqrt(float(pos.min())) if len(pos) else math.inf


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
