"""The camera interface: `Camera` (intrinsics, pixel <-> ray through a radial profile, the valid
field, construction from a field of view) and the Newton solver the profiles without a closed-form
inverse use. The models are in `datagen.cameras.models`; the conventions in `datagen.cameras`."""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property, lru_cache
from typing import ClassVar

import numpy as np

from datagen import DatagenError

FOV_AXES = ("horizontal", "vertical", "long")
FOV_KINDS = ("image", "focal")
NEWTON_MAX_ITERATIONS = 200  # (6-10 in practice; bisection-bound cases need more)
PLAIN_NEWTON_STEPS = 4  # from a first-order guess: ~1e-16 for all but the steepest corners


def solve_monotone(g, dg, target: np.ndarray, hi, guess: np.ndarray | None = None, args: tuple = ()) -> np.ndarray:
    """x in [0, hi] with g(x, *args) = target, for g increasing on [0, hi] with g(0) = 0 (hi may be
    inf). `hi` and each of `args` (the profile's parameters) are scalars or arrays that broadcast
    with `target`: one solve over cameras of many parameter sets.

    First a few plain Newton steps from `guess` (default: target, right to first order for every
    model here); what they leave unconverged, or outside [0, hi], goes to safeguarded Newton
    (rtsafe): a Newton step is taken when it stays inside the bracket [lo, up] (which shrinks with
    the sign of g(x) - target) and is under half the step before last; otherwise the bracket is
    halved (geometrically while it spans orders of magnitude). Converges for every target in
    [0, g(hi)); the caller masks the others out."""
    target = np.asarray(target, np.float64)
    hi = np.asarray(hi, np.float64)
    args = tuple(np.asarray(a, np.float64) for a in args)
    shape = np.broadcast_shapes(target.shape, hi.shape, *(a.shape for a in args),
                                *(() if guess is None else (np.shape(guess),)))
    if target.shape != shape:
        target = np.broadcast_to(target, shape)
    start = target if guess is None else guess
    x = np.array(start if np.shape(start) == shape else np.broadcast_to(start, shape), np.float64, copy=True)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for _ in range(PLAIN_NEWTON_STEPS):
            x -= (g(x, *args) - target) / dg(x, *args)
        res = g(x, *args) - target
        step = res / dg(x, *args)
        good = (np.abs(step) <= 1e-15 * np.abs(x)) & (x >= 0) & (x <= hi) & np.isfinite(x)
    x -= np.where(good, step, 0.0)
    if good.all():
        return x
    bad = ~good
    x[bad] = _solve_bracketed(g, dg, target[bad], np.broadcast_to(hi, shape)[bad],
                              tuple(np.broadcast_to(a, shape)[bad] for a in args))
    return x


def _solve_bracketed(g, dg, target: np.ndarray, hi: np.ndarray, args: tuple) -> np.ndarray:
    """solve_monotone's safeguarded Newton (rtsafe), vectorised over flat targets, bounds and parameters."""
    lo = np.zeros_like(target)
    bounded = np.isfinite(hi)
    up = np.where(bounded, hi, np.maximum(target, 1.0))
    if not bounded.all():  # an upper bracket by doubling (g grows without bound on an unbounded field)
        for _ in range(64):
            short = ~bounded & (g(up, *args) < target)
            if not short.any():
                break
            up = np.where(short, 2.0 * up, up)
    x = np.minimum(target, up)  # r = theta to first order for every model
    act = np.arange(x.size)  # the entries still moving; a converged one is left alone (a bisection
    xa, la, ua, ta, aa = x, lo, up, target, args  # step there would throw it back across its old bracket)
    dx_old = dx = ua - la
    for _ in range(NEWTON_MAX_ITERATIONS):
        res = g(xa, *aa) - ta
        la = np.where(res < 0, xa, la)
        ua = np.where(res > 0, xa, ua)
        d = dg(xa, *aa)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            step = xa - res / d
            fast = (step >= la) & (step <= ua) & np.isfinite(step) & (np.abs(2.0 * res) <= np.abs(dx_old * d))
            half = np.where((la > 0) & (ua > 4.0 * la), np.sqrt(la * ua), 0.5 * (la + ua))
        new = np.where(res == 0, xa, np.where(fast, step, half))
        dx_old, dx = dx, np.abs(new - xa)
        x[act] = new
        moving = dx > 1e-15 * np.abs(new)
        if not moving.any():
            break
        act, xa, la, ua, ta = act[moving], new[moving], la[moving], ua[moving], ta[moving]
        aa = tuple(a[moving] for a in aa)
        dx_old, dx = dx_old[moving], dx[moving]
    return x


@lru_cache(maxsize=1024)
def _field(cls, params: tuple) -> tuple:
    """A camera's (theta_max, r_max, bound) as floats, once per model and parameters (a view's
    camera is made several times over: the probe of its fov, the camera, a narrowed one)."""
    return tuple(float(x) for x in cls.field_of(params))


@dataclass(frozen=True)
class Camera:
    """A lens model with intrinsics: width x height pixels, focal lengths fx, fy and principal point
    cx, cy in pixels (OpenCV index convention), and the model's PARAMS (in order) as `params`."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    params: tuple = field(default=())

    model: ClassVar[str] = ""
    PARAMS: ClassVar[tuple[str, ...]] = ()
    PLANAR: ClassVar[bool] = False  # rays are (x, y, 1) up to scale: the renderer's fast path

    def __post_init__(self):
        w, h = self.width, self.height
        if not (type(w) is int and type(h) is int and w >= 1 and h >= 1):  # the usual case, cheaply
            for name in ("width", "height"):
                v = getattr(self, name)
                if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                    raise DatagenError(f"camera {name} must be a positive integer, got {v!r}")
                object.__setattr__(self, name, int(v))
        fx, fy, cx, cy = float(self.fx), float(self.fy), float(self.cx), float(self.cy)
        if not (fx > 0 and fy > 0 and math.isfinite(fx) and math.isfinite(fy) and math.isfinite(cx)
                and math.isfinite(cy)):
            for name, v in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)):
                if not math.isfinite(v) or (name in ("fx", "fy") and v <= 0):
                    raise DatagenError(f"camera {name} must be {'positive and ' if name[0] == 'f' else ''}finite, "
                                       f"got {getattr(self, name)!r}")
        set_ = object.__setattr__
        set_(self, "fx", fx)
        set_(self, "fy", fy)
        set_(self, "cx", cx)
        set_(self, "cy", cy)
        params = tuple(map(float, self.params))
        if len(params) != len(self.PARAMS):
            raise DatagenError(f"{self.model} camera takes {len(self.PARAMS)} parameter(s) "
                               f"({', '.join(self.PARAMS) or 'none'}), got {len(params)}")
        for name, v in zip(self.PARAMS, params):
            if not math.isfinite(v):
                raise DatagenError(f"{self.model} camera: {name} must be finite, got {v!r}")
        set_(self, "params", params)
        self.check_params()

    # --- what a model defines: its profile over arrays of parameters ---
    # Each takes `p`, the PARAMS in order as scalars or arrays that broadcast with the argument (one
    # camera's tuple, or one entry per camera: datagen.cameras.overlap's `Cameras`); the methods below
    # call them with the camera's own tuple, so one formula serves one camera and many.

    @classmethod
    def params_ok(cls, p) -> np.ndarray:
        """Where the parameters are allowed (bool, p's shape); `params_problem` says why not."""
        return np.ones(np.broadcast_shapes(*(np.shape(x) for x in p)), bool)

    @classmethod
    def params_problem(cls, params: tuple) -> str:
        return ""

    @classmethod
    def radius_of(cls, p, theta):
        """Normalised image radius of the ray at incidence angle theta (radians), on the valid field."""
        raise NotImplementedError

    @classmethod
    def theta_of(cls, p, r, bound):
        """Incidence angle (radians) of the ray seen at normalised radius r < r_max; `bound` is the
        third entry of `field_of` (what a Newton inverse is bracketed by)."""
        raise NotImplementedError

    @classmethod
    def dradius_of(cls, p, theta):
        """d radius / d theta on the valid field (1 at theta = 0): what a tangent of the sphere
        becomes in the image (the fields' Jacobian, `datagen.cameras.fields`)."""
        raise NotImplementedError

    @classmethod
    def field_of(cls, p) -> tuple:
        """(theta_max, r_max, bound) as arrays of p's broadcast shape: rays with theta < theta_max
        (radians) have a pixel, pixels at normalised radius r < r_max a ray (r_max may be inf)."""
        raise NotImplementedError

    @classmethod
    def _r_max_of(cls, p, theta_max):
        """radius(theta_max) where it is finite and >= 0, else inf (a pole: the plane is unbounded)."""
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            r = cls.radius_of(p, theta_max)
        return np.where(np.isfinite(r) & (r >= 0), r, np.inf)

    @classmethod
    def rays_of(cls, p, field, fx, fy, cx, cy, u, v):
        """pixel_to_ray over arrays (every argument broadcasts): (rays (..., 3), valid, r), r the
        normalised radius."""
        x, y = (np.asarray(u, np.float64) - cx) / fx, (np.asarray(v, np.float64) - cy) / fy
        r = np.hypot(x, y)
        valid = r < field[1]
        theta = cls.theta_of(p, np.where(valid, r, 0.0), field[2])
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(r > 0, np.sin(theta) / r, 1.0)  # sin(theta)/r -> 1 at the centre (slope 1)
        parts = (x * scale, y * scale, np.cos(theta))
        if not parts[0].shape == parts[1].shape == parts[2].shape:  # (parameters of more cameras than pixels)
            parts = np.broadcast_arrays(*parts)
        rays = np.stack(parts, axis=-1)
        if valid.shape != rays.shape[:-1]:
            valid = np.broadcast_to(valid, rays.shape[:-1])
        rays[~valid] = np.nan
        return rays, valid, r

    @classmethod
    def pixels_of(cls, p, field, fx, fy, cx, cy, rays):
        """ray_to_pixel over arrays (p, field and intrinsics broadcast with rays[..., 0])."""
        d = np.asarray(rays, np.float64)
        X, Y, Z = d[..., 0], d[..., 1], d[..., 2]
        rho = np.hypot(X, Y)
        theta = np.arctan2(rho, Z)
        valid = (theta < field[0]) & ((rho > 0) | (Z > 0))
        r = cls.radius_of(p, np.where(valid, theta, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(rho > 0, r / rho, 0.0)
        u = np.where(valid, fx * X * scale + cx, np.nan)
        v = np.where(valid, fy * Y * scale + cy, np.nan)
        return u, v, valid

    # --- one camera ---

    def check_params(self) -> None:
        """Refuse parameters the model does not allow (one-line DatagenError)."""
        if not self.params_ok(self.params).all():
            raise DatagenError(f"{self.model} camera: {self.params_problem(self.params)}")

    @cached_property
    def _field(self) -> tuple:
        return _field(type(self), self.params)

    def radius(self, theta):
        return self.radius_of(self.params, theta)

    def theta(self, r):
        return self.theta_of(self.params, r, self._field[2])

    def dradius(self, theta):
        return self.dradius_of(self.params, theta)

    @property
    def theta_max(self) -> float:
        """The valid field: rays with theta < theta_max (radians) have a pixel."""
        return self._field[0]

    @property
    def r_max(self) -> float:
        """The valid field in the image: pixels at normalised radius r < r_max have a ray (may be inf)."""
        return self._field[1]

    def param(self, name: str) -> float:
        return self.params[self.PARAMS.index(name)]

    def normalized(self, u, v):
        return (np.asarray(u, np.float64) - self.cx) / self.fx, (np.asarray(v, np.float64) - self.cy) / self.fy

    def pixel_to_ray(self, u, v):
        """(rays (..., 3) unit float64, valid (...) bool) through pixels (u, v); invalid rays are NaN."""
        return self.rays_of(self.params, self._field, self.fx, self.fy, self.cx, self.cy, u, v)[:2]

    def ray_to_pixel(self, rays):
        """(u, v, valid) of camera-frame directions (..., 3), any length; invalid pixels are NaN."""
        return self.pixels_of(self.params, self._field, self.fx, self.fy, self.cx, self.cy, rays)

    def pixel_rays(self):
        """(rays (height, width, 3), valid (height, width)) through every pixel centre."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        return self.pixel_to_ray(u, v)

    def all_pixels_valid(self) -> bool:
        """Every pixel centre has a ray: the valid field is the disc r < r_max (an ellipse in pixels),
        so it holds when the four corner pixels are inside (a model that overrides pixel_to_ray with
        another field must override this too)."""
        x, y = self.normalized([0.0, self.width - 1.0], [0.0, self.height - 1.0])
        return bool(np.hypot(np.abs(x).max(), np.abs(y).max()) < self.r_max)

    def in_image(self, u, v):
        """Pixels inside the image: u in [-0.5, width - 0.5), v likewise (index convention)."""
        u, v = np.asarray(u, np.float64), np.asarray(v, np.float64)
        return (u >= -0.5) & (u < self.width - 0.5) & (v >= -0.5) & (v < self.height - 0.5)

    def _edge_angle(self, du: float, dv: float) -> float:
        """Incidence angle (radians) of the image edge du, dv pixels from the principal point (clipped
        to the valid field)."""
        r = min(math.hypot(du / self.fx, dv / self.fy), self.r_max)
        return float(self.theta(np.float64(r))) if r < math.inf else self.theta_max

    @property
    def hfov_deg(self) -> float:
        """Angle between the rays through the left and right edge midpoints (through cy), degrees."""
        return math.degrees(self._edge_angle(self.cx + 0.5, 0) + self._edge_angle(self.width - 0.5 - self.cx, 0))

    @property
    def vfov_deg(self) -> float:
        """Angle between the rays through the top and bottom edge midpoints (through cx), degrees."""
        return math.degrees(self._edge_angle(0, self.cy + 0.5) + self._edge_angle(0, self.height - 0.5 - self.cy))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def resized(self, width: int, height: int) -> "Camera":
        """The same camera after resizing the image to width x height: pixel edges scale, so the
        continuous coordinate u + 1/2 scales by width' / width (index convention)."""
        sx, sy = width / self.width, height / self.height
        return replace(self, width=int(width), height=int(height), fx=self.fx * sx, fy=self.fy * sy,
                       cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5)

    def with_focal(self, f: float) -> "Camera":
        return replace(self, fx=float(f), fy=float(f) * self.fy / self.fx)

    def to_dict(self) -> dict:
        """The manifest's camera fields (views.parquet)."""
        return {"camera_model": self.model, "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "camera_params": list(self.params)}

    # --- construction from a field of view ---

    @classmethod
    def from_fov(cls, width: int, height: int, fov_deg: float, *, axis: str = "horizontal", kind: str = "image",
                 params=()) -> "Camera":
        """Square pixels, the principal point at the image centre ((width - 1) / 2, (height - 1) / 2),
        and the focal length that gives `fov_deg` across the image along `axis` (horizontal: the
        width, vertical: the height, long: the longer side).

        kind "image": the fov is the angle between the rays through the two edge midpoints on that
        axis, under this lens (f = (side / 2) / radius(fov / 2)); kind "focal": f is the pinhole
        focal length of that fov, (side / 2) / tan(fov / 2), whatever the lens (GeoCalib's convention).
        The two agree for the pinhole."""
        if axis not in FOV_AXES:
            raise DatagenError(f"fov axis {axis!r}: use {', '.join(FOV_AXES)}")
        if kind not in FOV_KINDS:
            raise DatagenError(f"fov kind {kind!r}: use {', '.join(FOV_KINDS)}")
        side = {"horizontal": width, "vertical": height, "long": max(width, height)}[axis]
        probe = cls(width, height, 1.0, 1.0, (width - 1) / 2.0, (height - 1) / 2.0, tuple(params))
        fov = float(fov_deg)
        half = np.deg2rad(fov) / 2.0
        if kind == "focal":
            if not 0.0 < fov < 180.0:
                raise DatagenError(f"fov {fov:g} (kind focal) must be in (0, 180) degrees")
            f = (side / 2.0) / np.tan(half)
        else:
            limit = 2.0 * math.degrees(probe.theta_max)
            if not 0.0 < fov < limit:
                raise DatagenError(f"fov {fov:g} is outside the {cls.model} camera's valid field "
                                   f"(0, {limit:.6g}) degrees{probe._describe()}")
            f = (side / 2.0) / probe.radius(half)
        f = float(f)
        if not (f > 0 and math.isfinite(f)):
            raise DatagenError(f"fov {fov:g}: no focal length gives it with this {cls.model} camera{probe._describe()}")
        object.__setattr__(probe, "fx", f)  # (the probe has not escaped: set its focal length in place)
        object.__setattr__(probe, "fy", f)
        return probe

    def _describe(self) -> str:
        return f" with {', '.join(f'{n}={v:g}' for n, v in zip(self.PARAMS, self.params))}" if self.PARAMS else ""
