"""Overlap as a fraction: the share of image 1 whose rays fall inside image 2, vectorised over pairs.

For a pair of cameras and R_rel = R2 R1^T (camera-1 coordinates -> camera-2 coordinates, the
README's convention), `overlap_fraction(cams1, cams2, r_rel)` is the share of image 1's area (its
pixels, taken continuously: the limit of counting pixel centres at ever finer resolution) whose
rays d1 land, as d2 = R_rel d1, inside image 2 -- in [-0.5, w2 - 0.5) x [-0.5, h2 - 0.5) (index
convention) and inside image 2's lens's valid field. Where image 1's own lens leaves pixels without
a ray (a fisheye's black corners), the share is of the pixels that have one. The reverse direction
is the same function with the cameras swapped and R_rel^T (`pair_overlaps` gives both).

It is a function of rotation only: exact for two views of one panorama (they share a centre); for
views of two panoramas it is the overlap at infinite depth (the translation is ignored), which is
what the panoramas' distant content shows and an upper bound on what near content shares.

Two methods (the details at `_exact` and `_grid`; their measured errors in docs/renderer.md):
- `exact` (both cameras pinhole): camera 2's image is the cone of four half-spaces n_k . d2 >= 0
  through its centre (they imply z2 >= 0: rays behind camera 2 drop out without a special case);
  on image 1's plane each is a half-plane, and the overlap is image 1's rectangle cut by the four,
  its area by Green's theorem over the boundary lines (pixels are affine in x, y on that plane).
- `grid` (any lens): image 1 in grid x grid cells, each two triangles; at every node a value that is
  > 0 exactly where its ray lands inside image 2, the boundary found on each triangle edge where the
  value changes sign (linear for pinhole pairs, else Illinois steps on the true value), and each
  triangle's share the corner those crossings cut off.

Cameras come as `Cameras`: one lens model, per-pair arrays of sizes, intrinsics and parameters.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from datagen import DatagenError
from datagen.cameras.base import Camera
from datagen.cameras.models import camera_class

GRID = 32  # cells per side of the grid method (measured error: docs/renderer.md)
METHODS = ("auto", "exact", "grid")
CHUNK = 8192  # pairs per block of the exact method: keeps the temporaries in cache
GRID_POINTS = 1 << 18  # rays per block of the grid method


@dataclass(frozen=True)
class Cameras:
    """Cameras of one lens model as arrays over pairs: width, height (int), fx, fy, cx, cy (float)
    of shape (m,), params (m, P) in the model's PARAMS order."""
    model: str
    width: np.ndarray
    height: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    params: np.ndarray

    @classmethod
    def from_columns(cls, model: str, width, height, fx, fy, cx, cy, params=None) -> "Cameras":
        """From views-table columns (`camera_model` one value, the rest arrays; `params` (m, P), a list
        of lists, or None for a model without parameters). Values are checked as `Camera` checks them."""
        kind = camera_class(model)
        cols = [np.atleast_1d(np.asarray(c, np.float64)) for c in (fx, fy, cx, cy)]
        w, h = (np.atleast_1d(np.asarray(c)) for c in (width, height))
        m = len(cols[0])
        p = np.zeros((m, 0)) if params is None else np.asarray(
            [list(x) for x in params] if not isinstance(params, np.ndarray) else params, np.float64).reshape(m, -1)
        if p.shape[1] != len(kind.PARAMS):
            raise DatagenError(f"{model} cameras take {len(kind.PARAMS)} parameter(s), got {p.shape[1]}")
        if any(len(c) != m for c in (*cols, w, h)):
            raise DatagenError("camera columns of different lengths")
        if not (np.issubdtype(w.dtype, np.integer) and np.issubdtype(h.dtype, np.integer)) or (w < 1).any() or (h < 1).any():
            raise DatagenError("camera width and height must be positive integers")
        fxa, fya, cxa, cya = cols
        ok = np.isfinite(cols).all(axis=0) & (fxa > 0) & (fya > 0) & np.isfinite(p).all(axis=1)
        if not ok.all():
            k = int(np.flatnonzero(~ok)[0])
            raise DatagenError(f"camera {k}: fx, fy must be positive and finite, cx, cy and parameters finite")
        if len(kind.PARAMS):  # the model's own parameter rules (one Camera per distinct parameter set)
            for row in np.unique(p, axis=0):
                kind(1, 1, 1.0, 1.0, 0.0, 0.0, tuple(row))
        return cls(kind.model, w.astype(np.int64), h.astype(np.int64), fxa, fya, cxa, cya, p)

    @classmethod
    def from_cameras(cls, cams: Sequence[Camera]) -> "Cameras":
        models = {c.model for c in cams}
        if len(models) != 1:
            raise DatagenError(f"Cameras holds one lens model, got {', '.join(sorted(models)) or 'none'}")
        return cls.from_columns(models.pop(), [c.width for c in cams], [c.height for c in cams],
                                [c.fx for c in cams], [c.fy for c in cams], [c.cx for c in cams],
                                [c.cy for c in cams], [c.params for c in cams])

    def __len__(self) -> int:
        return len(self.fx)

    def take(self, idx) -> "Cameras":
        idx = idx if isinstance(idx, slice) else np.asarray(idx, np.int64)
        return Cameras(self.model, *(getattr(self, k)[idx] for k in ("width", "height", "fx", "fy", "cx", "cy",
                                                                      "params")))

    def camera(self, i: int) -> Camera:
        return camera_class(self.model)(int(self.width[i]), int(self.height[i]), float(self.fx[i]),
                                        float(self.fy[i]), float(self.cx[i]), float(self.cy[i]),
                                        tuple(self.params[i].tolist()))

    def groups(self) -> tuple[np.ndarray, np.ndarray]:
        """(first index of each distinct camera, the group of every element): the lens work that has
        no vectorised form over parameters is done once per distinct camera."""
        rows = np.column_stack([self.width, self.height, self.fx, self.fy, self.cx, self.cy, self.params])
        _, first, inverse = np.unique(rows, axis=0, return_index=True, return_inverse=True)
        return first, inverse.ravel()


def _rotations(r_rel, m: int) -> np.ndarray:
    r = np.asarray(r_rel, np.float64)
    r = np.broadcast_to(r, (m, 3, 3)) if r.shape == (3, 3) else r
    if r.shape != (m, 3, 3):
        raise DatagenError(f"r_rel of shape {r.shape}: expected ({m}, 3, 3) or (3, 3)")
    if not np.isfinite(r).all():
        raise DatagenError("r_rel holds a value that is not finite")
    return r


def _checked(cams1: Cameras, cams2: Cameras, r_rel, method: str, grid: int) -> tuple[np.ndarray, bool]:
    """The rotations (m, 3, 3) and whether the exact method applies, after the checks of the inputs."""
    if method not in METHODS:
        raise DatagenError(f"overlap method {method!r}: use {', '.join(METHODS)}")
    if len(cams2) != len(cams1):
        raise DatagenError(f"{len(cams1)} cameras 1 and {len(cams2)} cameras 2")
    r, pinholes = _rotations(r_rel, len(cams1)), cams1.model == cams2.model == "pinhole"
    if method == "exact" and not pinholes:
        raise DatagenError(f"the exact overlap is for pinhole pairs ({cams1.model}, {cams2.model}): use grid")
    if int(grid) < 1:
        raise DatagenError(f"overlap grid must be at least 1, got {grid}")
    return r, pinholes and method != "grid"


def _exact_chunks(cams1: Cameras, cams2: Cameras, r: np.ndarray, both: bool) -> tuple[np.ndarray, np.ndarray]:
    """The exact shares of image 1 in image 2 and (`both`, else zeros) the reverse, CHUNK pairs at a
    time; pairs whose overlap is all or nothing (`_all_or_nothing`) skip the clip."""
    m = len(cams1)
    f12, f21 = np.zeros(m), np.zeros(m)
    for a in range(0, m, CHUNK):
        b = min(m, a + CHUNK)
        c1, c2 = cams1.take(slice(a, b)), cams2.take(slice(a, b))
        empty, whole = _all_or_nothing(c1, c2, r[a:b])
        rest = ~empty if both else ~(empty | whole)  # (image 2's share of a whole image 1 needs the clip)
        f12[a:b] = np.where(whole, 1.0, 0.0)
        rest = np.flatnonzero(rest)
        if len(rest):
            f12[a + rest], f21[a + rest] = _exact(c1.take(rest), c2.take(rest), r[a:b][rest])
    return f12, f21


def overlap_fraction(cams1: Cameras, cams2: Cameras, r_rel, *, method: str = "auto", grid: int = GRID) -> np.ndarray:
    """(m,) share of image 1 whose rays fall inside image 2 (see the module docstring), for the m
    pairs (cams1[k], cams2[k], r_rel[k]). method: `exact` (pinhole pairs only), `grid` (any lens,
    `grid` x `grid` cells), `auto` (exact where both are pinhole, else grid)."""
    r, exact = _checked(cams1, cams2, r_rel, method, grid)
    if exact:
        return _exact_chunks(cams1, cams2, r, both=False)[0]
    m = len(cams1)
    out = np.empty(m)
    step = max(1, GRID_POINTS // (int(grid) ** 2))
    for a in range(0, m, step):
        b = min(m, a + step)
        out[a:b] = _grid(cams1.take(slice(a, b)), cams2.take(slice(a, b)), r[a:b], int(grid))
    return out


def pair_overlaps(cams1: Cameras, cams2: Cameras, r_rel, **kw) -> tuple[np.ndarray, np.ndarray]:
    """(share of image 1 inside image 2, share of image 2 inside image 1) for each pair. Exact: both
    from one clip (the overlap polygon on image 1's plane, and its projection onto image 2's)."""
    r, exact = _checked(cams1, cams2, r_rel, kw.get("method", "auto"), kw.get("grid", GRID))
    if exact:
        return _exact_chunks(cams1, cams2, r, both=True)
    return overlap_fraction(cams1, cams2, r, **kw), overlap_fraction(cams2, cams1, np.swapaxes(r, -1, -2), **kw)


# --- exact: the rectangle clipped by camera 2's four half-spaces ---

def _edges(c: Cameras) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The four half-spaces n . d >= 0 (n as its three components, each (m,)) whose intersection
    is the cone of a pinhole's image: u >= -0.5, u <= w - 0.5, v >= -0.5, v <= h - 0.5 (for z > 0)."""
    z = np.zeros_like(c.fx)
    return [(c.fx, z, c.cx + 0.5), (-c.fx, z, c.width - 0.5 - c.cx),
            (z, c.fy, c.cy + 0.5), (z, -c.fy, c.height - 0.5 - c.cy)]


def _all_or_nothing(c1: Cameras, c2: Cameras, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(empty, whole) per pinhole pair from image 1's four corners: the rectangle is outside one of
    camera 2's half-planes when all four corners are (share 0), inside all when every corner is (1)."""
    xs = ((-0.5 - c1.cx) / c1.fx, (c1.width - 0.5 - c1.cx) / c1.fx)
    ys = ((-0.5 - c1.cy) / c1.fy, (c1.height - 0.5 - c1.cy) / c1.fy)
    empty = np.zeros(len(c1), bool)
    whole = np.ones(len(c1), bool)
    for n0, n1, n2 in _edges(c2):
        a, b, c = (n0 * r[:, 0, k] + n1 * r[:, 1, k] + n2 * r[:, 2, k] for k in range(3))
        s = [a * x + b * y + c for x in xs for y in ys]
        empty |= (s[0] < 0) & (s[1] < 0) & (s[2] < 0) & (s[3] < 0)
        whole &= (s[0] > 0) & (s[1] > 0) & (s[2] > 0) & (s[3] > 0)
    return empty, whole & ~empty


_COINCIDENT = 1e-12  # |distance| (normalised image units) under which two parallel lines are one


def _exact(c1: Cameras, c2: Cameras, r: np.ndarray) -> np.ndarray:
    """The area of image 1's rectangle clipped by camera 2's half-planes, by Green's theorem: the
    region is the intersection of 8 half-planes a x + b y + c >= 0 (the rectangle's 4, camera 2's
    4), and its area is the sum over the 8 boundary lines of (1/2) P x Q for the segment P -> Q of
    each line that the other 7 leave (traversed with the region on its left). Every step is
    elementwise over the pairs: no polygon bookkeeping. (share of image 1, share of image 2): the
    second is the area of the same segments projected onto image 2's plane, over its rectangle's."""
    x0, x1 = (-0.5 - c1.cx) / c1.fx, (c1.width - 0.5 - c1.cx) / c1.fx
    y0, y1 = (-0.5 - c1.cy) / c1.fy, (c1.height - 0.5 - c1.cy) / c1.fy
    one, zero = np.ones_like(x0), np.zeros_like(x0)
    lines = [(one, zero, -x0), (-one, zero, x1), (zero, one, -y0), (zero, -one, y1)]
    for n0, n1, n2 in _edges(c2):  # n . (R d1) = (R^T n) . d1, and d1 = (x, y, 1) on image 1's plane
        lines.append(tuple(n0 * r[:, 0, k] + n1 * r[:, 1, k] + n2 * r[:, 2, k] for k in range(3)))
    empty = np.zeros(len(x0), bool)
    norm = []
    for a, b, c in lines:  # unit normals; a plane parallel to image 1's is all or nothing
        h = np.hypot(a, b)
        flat = ~(h > 1e-14 * (np.abs(c) + 1.0))
        empty |= flat & (c < 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            norm.append((np.where(flat, 0.0, a / h), np.where(flat, 0.0, b / h), np.where(flat, np.sign(c), c / h),
                         flat))
    area, area2 = np.zeros(len(x0)), np.zeros(len(x0))
    for i, (ai, bi, ci, flat_i) in enumerate(norm):
        px, py = -ci * ai, -ci * bi  # the point of the line nearest the origin; along it: (bi, -ai)
        lo, hi = np.full(len(x0), -np.inf), np.full(len(x0), np.inf)
        out = flat_i.copy()
        for j, (aj, bj, cj, _) in enumerate(norm):
            if j == i:
                continue
            rate = aj * bi - bj * ai  # d s_j / dt along line i
            val = aj * px + bj * py + cj  # s_j at t = 0
            parallel = np.abs(rate) <= 1e-15
            # parallel: outside s_j, or the same line and orientation as an earlier one (counted once)
            out |= parallel & ((val < -_COINCIDENT) | ((np.abs(val) <= _COINCIDENT) & (aj * ai + bj * bi > 0) & (j < i)))
            with np.errstate(divide="ignore", invalid="ignore"):
                t = -val / rate
            lo = np.where(~parallel & (rate > 0), np.maximum(lo, t), lo)
            hi = np.where(~parallel & (rate < 0), np.minimum(hi, t), hi)
        seg = ~out & (lo < hi)
        lo, hi = np.where(seg, lo, 0.0), np.where(seg, hi, 0.0)
        p_x, p_y, q_x, q_y = px + lo * bi, py - lo * ai, px + hi * bi, py - hi * ai
        area += np.where(seg, 0.5 * (p_x * q_y - p_y * q_x), 0.0)
        # the same segment on image 2's plane: lines stay lines under the central projection, and the
        # region lies strictly in front of camera 2 (its four half-spaces meet at the centre only)
        Px, Py, Pz = (r[:, k, 0] * p_x + r[:, k, 1] * p_y + r[:, k, 2] for k in range(3))
        Qx, Qy, Qz = (r[:, k, 0] * q_x + r[:, k, 1] * q_y + r[:, k, 2] for k in range(3))
        with np.errstate(divide="ignore", invalid="ignore"):
            area2 += np.where(seg, 0.5 * (Px * Qy - Py * Qx) / (Pz * Qz), 0.0)
    area, area2 = np.where(empty, 0.0, area), np.where(empty, 0.0, np.abs(area2))
    rect2 = (c2.width / c2.fx) * (c2.height / c2.fy)  # image 2's rectangle on its plane z2 = 1
    return np.clip(area / ((x1 - x0) * (y1 - y0)), 0.0, 1.0), np.clip(area2 / rect2, 0.0, 1.0)


# --- grid: a margin at the nodes of a grid over image 1, its positive area per triangle ---

REFINE_STEPS = 6  # Illinois steps per grid edge that the image-2 boundary crosses (lenses other than pinhole pairs)


def _nodes(c: Cameras, g: int) -> tuple[np.ndarray, np.ndarray]:
    """(m, g + 1, g + 1) index-convention pixel positions of the nodes of a g x g grid of equal cells
    over each image 1, edges included."""
    f = np.arange(g + 1) / g
    u = -0.5 + f[None, None, :] * c.width[:, None, None] + np.zeros((1, g + 1, 1))
    v = -0.5 + f[None, :, None] * c.height[:, None, None] + np.zeros((1, 1, g + 1))
    return u, v


def _rays(c: Cameras, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rays (m, ..., 3), margin (m, ...)) at image-1 pixels (u, v) (m, ...): pinhole rays are
    (x, y, 1) (unnormalised, so a plane through the centre is linear across image 1); margin > 0
    where the pixel has a ray (r_max - r, normalised units; 1 for a lens whose field covers the plane)."""
    ex = (slice(None),) + (None,) * (u.ndim - 1)
    if c.model == "pinhole":  # vectorised over the intrinsics
        x, y = (u - c.cx[ex]) / c.fx[ex], (v - c.cy[ex]) / c.fy[ex]
        return np.stack([x, y, np.ones_like(x)], -1), np.ones(x.shape)
    first, group = c.groups()
    rays, margin = np.empty(u.shape + (3,)), np.empty(u.shape)
    for j, i in enumerate(first):  # once per distinct camera (the inverse profile has no array form)
        cam = c.camera(int(i))
        sel = group == j
        d, ok = cam.pixel_to_ray(u[sel], v[sel])
        x, y = cam.normalized(u[sel], v[sel])
        rays[sel] = np.where(ok[..., None], d, (0.0, 0.0, 1.0))
        margin[sel] = cam.r_max - np.hypot(x, y) if np.isfinite(cam.r_max) else 1.0
    return rays, margin


def _margin(c: Cameras, d: np.ndarray) -> np.ndarray:
    """(m, ...) > 0 where directions d (m, ..., 3) in camera coordinates land inside each image, on a
    valid pixel. A pinhole's is the least of its four edge planes' n . d / |n| (linear in d);
    another lens's the pixel distance to the nearest edge, -1 where the ray has no pixel."""
    ex = (slice(None),) + (None,) * (d.ndim - 2)
    if c.model == "pinhole":
        planes = []
        for n0, n1, n2 in _edges(c):
            k = 1.0 / np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
            planes.append((n0 * k)[ex] * d[..., 0] + (n1 * k)[ex] * d[..., 1] + (n2 * k)[ex] * d[..., 2])
        return np.minimum(np.minimum(planes[0], planes[1]), np.minimum(planes[2], planes[3]))
    first, group = c.groups()
    out = np.empty(d.shape[:-1])
    for j, i in enumerate(first):
        cam = c.camera(int(i))
        sel = group == j
        u, v, ok = cam.ray_to_pixel(d[sel])
        edge = np.minimum(np.minimum(u + 0.5, cam.width - 0.5 - u), np.minimum(v + 0.5, cam.height - 0.5 - v))
        out[sel] = np.where(ok, edge, -1.0)
    return out


def _value(c1: Cameras, c2: Cameras, r: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(inside, have) at image-1 pixels (u, v) (m, ...): > 0 where the pixel's ray lands inside
    image 2, and > 0 where the pixel has a ray at all."""
    rays, have = _rays(c1, u, v)
    d2 = np.einsum("mij,m...j->m...i", r, rays)
    return np.minimum(have, _margin(c2, d2)), have


def _crossings(a, b, ua, va, ub, vb, refine) -> np.ndarray:
    """Where along the grid edges a -> b (values fa, fb, positions (ua, va) -> (ub, vb), each (m, ...))
    the value crosses 0, as a fraction from a: the linear estimate fa / (fa - fb), then, where
    `refine` is given (a function of flat pair indices and positions), Illinois (regula falsi) steps
    on the true value along each crossed edge, so the boundary is found where it is, not where a
    line through two far-apart margins puts it."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = a / (a - b)
    cross = (a > 0) != (b > 0)
    if refine is None or not cross.any():
        return t
    idx = np.nonzero(cross)
    k = idx[0]
    lo, hi = np.zeros(len(k)), np.ones(len(k))  # the bracket, as fractions, and the values at its ends
    flo, fhi = a[idx], b[idx]
    u0, v0, du, dv = ua[idx], va[idx], (ub - ua)[idx], (vb - va)[idx]
    side = np.zeros(len(k), np.int8)
    for _ in range(REFINE_STEPS):
        with np.errstate(divide="ignore", invalid="ignore"):
            x = lo + (hi - lo) * flo / (flo - fhi)
        x = np.where(np.isfinite(x), np.clip(x, lo, hi), 0.5 * (lo + hi))
        fx = refine(k, u0 + x * du, v0 + x * dv)
        left = (fx > 0) == (flo > 0)  # the root is in [x, hi]
        lo, flo = np.where(left, x, lo), np.where(left, fx, flo)
        hi, fhi = np.where(left, hi, x), np.where(left, fhi, fx)
        # Illinois: halve the value of the end that stayed twice in a row
        fhi = np.where(left & (side == 1), 0.5 * fhi, fhi)
        flo = np.where(~left & (side == -1), 0.5 * flo, flo)
        side = np.where(left, 1, -1).astype(np.int8)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = lo + (hi - lo) * flo / (flo - fhi)
    t = t.copy()
    t[idx] = np.where(np.isfinite(x), np.clip(x, lo, hi), 0.5 * (lo + hi))
    return t


def _triangle_area(pa, pb, pc, tab, tac, tbc) -> np.ndarray:
    """Share of the triangle (a, b, c) where the value is > 0, from the signs at its vertices and the
    crossings along its edges (fractions from the first-named vertex): the vertex whose sign differs
    from the other two cuts off the corner spanned by the crossings on its two edges."""
    A, B, C = pa > 0, pb > 0, pc > 0
    k = A.astype(np.int8) + B + C
    with np.errstate(invalid="ignore"):  # (NaN fractions on edges no boundary crosses are not used)
        corner = np.where(B == C, tab * tac, np.where(A == C, (1.0 - tab) * tbc, (1.0 - tac) * (1.0 - tbc)))
    lone_inside = np.where(B == C, A, np.where(A == C, B, C))
    return np.where(k == 3, 1.0, np.where(k == 0, 0.0, np.where(lone_inside, corner, 1.0 - corner)))


def _area(f, u, v, refine=None) -> np.ndarray:
    """(m,) area, in cells, where a value given at the nodes (m, g + 1, g + 1) is > 0: each cell split
    along its diagonal into two triangles, the boundary crossing each edge at `_crossings`."""
    a, b, c, d = f[:, :-1, :-1], f[:, :-1, 1:], f[:, 1:, :-1], f[:, 1:, 1:]
    P = [(u[:, :-1, :-1], v[:, :-1, :-1]), (u[:, :-1, 1:], v[:, :-1, 1:]), (u[:, 1:, :-1], v[:, 1:, :-1]),
         (u[:, 1:, 1:], v[:, 1:, 1:])]
    tab = _crossings(a, b, *P[0], *P[1], refine)  # top edge
    tad = _crossings(a, d, *P[0], *P[3], refine)  # the diagonal
    tac = _crossings(a, c, *P[0], *P[2], refine)  # left edge
    tbd = _crossings(b, d, *P[1], *P[3], refine)  # right edge
    tcd = _crossings(c, d, *P[2], *P[3], refine)  # bottom edge
    return 0.5 * (_triangle_area(a, b, d, tab, tad, tbd) + _triangle_area(a, d, c, tad, tac, 1.0 - tcd)).sum((1, 2))


def _grid(c1: Cameras, c2: Cameras, r: np.ndarray, g: int) -> np.ndarray:
    u, v = _nodes(c1, g)
    inside, have = _value(c1, c2, r, u, v)
    if c1.model == c2.model == "pinhole":  # both values are linear in (u, v) on each piece: no refining
        refine_in = refine_have = None
    else:
        def refine_in(k, uu, vv):
            return _value(c1.take(k), c2.take(k), r[k], uu[:, None], vv[:, None])[0][:, 0]

        def refine_have(k, uu, vv):
            return _rays(c1.take(k), uu[:, None], vv[:, None])[1][:, 0]
    area_in = _area(inside, u, v, refine_in)
    valid = _area(have, u, v, refine_have)
    return np.where(valid > 0, area_in / np.maximum(valid, 1e-300), 0.0)
