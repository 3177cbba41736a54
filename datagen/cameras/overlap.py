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
- `grid` (any lens, any two models; `datagen.cameras.overlap_grid`): image 1 in grid x grid cells,
  each two triangles; at every node a value that is > 0 exactly where its ray lands inside image 2,
  the boundary found on each triangle edge where the value changes sign (linear for pinhole pairs,
  else Illinois steps on the true value), and each triangle's share the corner those crossings cut
  off; pairs whose cones already decide it (no overlap, or image 1 inside image 2) skip the grid.

Cameras come as `Cameras` (`datagen.cameras.arrays`): one lens model per side, per-pair arrays of
sizes, intrinsics and parameters; the two sides may be different models. Every step is one array
call over the pairs, each camera with its own parameters (no loop over cameras): ~800-1,500
pairs/s both directions for distinct kb or radial cameras (docs/pairs.md), the exact ~500K pairs/s.
"""
from __future__ import annotations

import numpy as np

from datagen import DatagenError
from datagen.cameras.arrays import Cameras, pinhole_edges
from datagen.cameras.overlap_grid import GRID, grid_overlap

__all__ = ["Cameras", "GRID", "METHODS", "overlap_fraction", "pair_overlaps"]
METHODS = ("auto", "exact", "grid")
CHUNK = 8192  # pairs per block of the exact method: keeps the temporaries in cache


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
    return grid_overlap(cams1, cams2, r, int(grid))


def pair_overlaps(cams1: Cameras, cams2: Cameras, r_rel, **kw) -> tuple[np.ndarray, np.ndarray]:
    """(share of image 1 inside image 2, share of image 2 inside image 1) for each pair. Exact: both
    from one clip (the overlap polygon on image 1's plane, and its projection onto image 2's)."""
    r, exact = _checked(cams1, cams2, r_rel, kw.get("method", "auto"), kw.get("grid", GRID))
    if exact:
        return _exact_chunks(cams1, cams2, r, both=True)
    return overlap_fraction(cams1, cams2, r, **kw), overlap_fraction(cams2, cams1, np.swapaxes(r, -1, -2), **kw)


# --- exact: the rectangle clipped by camera 2's four half-spaces ---

def _all_or_nothing(c1: Cameras, c2: Cameras, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(empty, whole) per pinhole pair from image 1's four corners: the rectangle is outside one of
    camera 2's half-planes when all four corners are (share 0), inside all when every corner is (1)."""
    xs = ((-0.5 - c1.cx) / c1.fx, (c1.width - 0.5 - c1.cx) / c1.fx)
    ys = ((-0.5 - c1.cy) / c1.fy, (c1.height - 0.5 - c1.cy) / c1.fy)
    empty = np.zeros(len(c1), bool)
    whole = np.ones(len(c1), bool)
    for n0, n1, n2 in pinhole_edges(c2):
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
    for n0, n1, n2 in pinhole_edges(c2):  # n . (R d1) = (R^T n) . d1, and d1 = (x, y, 1) on image 1's plane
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
