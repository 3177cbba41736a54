"""The grid method of `datagen.cameras.overlap` (any lens): image 1 in grid x grid cells, each two
triangles; at every node a value that is > 0 exactly where its ray lands inside image 2, the
boundary found on each triangle edge where the value changes sign (linear for pinhole pairs, else
Illinois steps on the true value), and each triangle's share the corner those crossings cut off.
Pairs whose cones decide them (image 1 wholly outside image 2, or inside it) skip the grid. Every
step is one array call over the pairs and their cameras' own parameters."""
from __future__ import annotations

import numpy as np

from datagen.cameras.arrays import Cameras, pinhole_edges

GRID = 32  # cells per side of the grid method (measured error: docs/renderer.md)
GRID_POINTS = 1 << 18  # rays per block of the grid method


def grid_overlap(c1: Cameras, c2: Cameras, r: np.ndarray, g: int = GRID) -> np.ndarray:
    """(m,) share of image 1 whose rays land in image 2 (the module docstring of overlap), m pairs."""
    empty, whole = _by_cones(c1, c2, r)  # (the grid's own answer for these, without the grid)
    out = np.where(whole, 1.0, 0.0)
    rest = np.flatnonzero(~(empty | whole))
    step = max(1, GRID_POINTS // (int(g) ** 2))
    for a in range(0, len(rest), step):
        k = rest[a:a + step]
        out[k] = _grid(c1.take(k), c2.take(k), r[k], int(g))
    return out


REFINE_STEPS = 6  # Illinois steps per grid edge that the image-2 boundary crosses (lenses other than pinhole pairs)
REFINE_TOL = 1e-4  # an edge whose estimate moved less than this (a fraction of the edge) is done


def _nodes(c: Cameras, g: int) -> tuple[np.ndarray, np.ndarray]:
    """(m, g + 1, g + 1) index-convention pixel positions of the nodes of a g x g grid of equal cells
    over each image 1, edges included."""
    f = np.arange(g + 1) / g
    u = -0.5 + f[None, None, :] * c.width[:, None, None] + np.zeros((1, g + 1, 1))
    v = -0.5 + f[None, :, None] * c.height[:, None, None] + np.zeros((1, 1, g + 1))
    return u, v


def _rays(c: Cameras, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rays (m, ..., 3), margin (m, ...)) at image-1 pixels (u, v) (m, ...): pinhole rays are
    (x, y, 1) (unnormalised, so a plane through the centre is linear across image 1); margin
    `_have`'s."""
    ex = (slice(None),) + (None,) * (u.ndim - 1)
    if c.model == "pinhole":  # vectorised over the intrinsics
        x, y = (u - c.cx[ex]) / c.fx[ex], (v - c.cy[ex]) / c.fy[ex]
        return np.stack([x, y, np.ones_like(x)], -1), np.ones(x.shape)
    kind, p, field, fx, fy, cx, cy = c.lens(ex)  # every camera its own parameters: one array call
    rays, ok, r = kind.rays_of(p, field, fx, fy, cx, cy, u, v)
    rays = np.where(ok[..., None], rays, (0.0, 0.0, 1.0))
    r_max = field[1]
    return rays, np.where(np.isfinite(r_max), r_max - r, 1.0)


def _have(c: Cameras, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(m, ...) > 0 where image-1 pixels (u, v) have a ray: r_max - r (normalised units; 1 for a lens
    whose field covers the plane), from the intrinsics alone."""
    if c.model == "pinhole":
        return np.ones(u.shape)
    ex = (slice(None),) + (None,) * (u.ndim - 1)
    r_max = c.field[1][ex]
    r = np.hypot((u - c.cx[ex]) / c.fx[ex], (v - c.cy[ex]) / c.fy[ex])
    return np.where(np.isfinite(r_max), r_max - r, 1.0)


def _cones(c: Cameras) -> tuple[np.ndarray, np.ndarray]:
    """(outer, inner) (m,) incidence angles: every valid pixel's ray is within `outer` of the optical
    axis (the farthest corner's, or the valid field's edge), and every ray within `inner` lands in
    the image, on a valid pixel (the nearest edge's; the profiles are increasing and radially
    symmetric)."""
    kind, p, field, *_ = c.lens((slice(None),))
    xs = np.abs(np.stack([(-0.5 - c.cx) / c.fx, (c.width - 0.5 - c.cx) / c.fx]))
    ys = np.abs(np.stack([(-0.5 - c.cy) / c.fy, (c.height - 0.5 - c.cy) / c.fy]))
    theta_max, r_max, bound = field
    out = []
    for r in (np.hypot(xs.max(0), ys.max(0)), np.minimum(xs.min(0), ys.min(0))):
        inside = r < r_max
        out.append(np.where(inside, kind.theta_of(p, np.where(inside, r, 0.0), bound), theta_max))
    return out[0], out[1]


_CONE_SLACK = 1e-9  # radians: a pair decided by the cones is so by more than round-off


def _by_cones(c1: Cameras, c2: Cameras, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(empty, whole) per pair, from the cones of `_cones`: image 1 shares nothing with image 2 when
    the angle between the optical axes exceeds both outer angles together; it lies inside image 2
    when that angle and its outer angle stay within image 2's inner angle."""
    axis = np.arccos(np.clip(r[:, 2, 2], -1.0, 1.0))  # camera 1's axis is R_rel e_z in camera 2
    out1, _ = _cones(c1)
    out2, in2 = _cones(c2)
    empty = axis > out1 + out2 + _CONE_SLACK
    return empty, ~empty & (axis + out1 < in2 - _CONE_SLACK)


def _margin(c: Cameras, d: np.ndarray) -> np.ndarray:
    """(m, ...) > 0 where directions d (m, ..., 3) in camera coordinates land inside each image, on a
    valid pixel. A pinhole's is the least of its four edge planes' n . d / |n| (linear in d);
    another lens's the pixel distance to the nearest edge, -1 where the ray has no pixel."""
    ex = (slice(None),) + (None,) * (d.ndim - 2)
    if c.model == "pinhole":
        planes = []
        for n0, n1, n2 in pinhole_edges(c):
            k = 1.0 / np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
            planes.append((n0 * k)[ex] * d[..., 0] + (n1 * k)[ex] * d[..., 1] + (n2 * k)[ex] * d[..., 2])
        return np.minimum(np.minimum(planes[0], planes[1]), np.minimum(planes[2], planes[3]))
    kind, p, field, fx, fy, cx, cy = c.lens(ex)
    u, v, ok = kind.pixels_of(p, field, fx, fy, cx, cy, d)
    w, h = c.width[ex], c.height[ex]
    edge = np.minimum(np.minimum(u + 0.5, w - 0.5 - u), np.minimum(v + 0.5, h - 0.5 - v))
    return np.where(ok, edge, -1.0)


def _value(c1: Cameras, c2: Cameras, r: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(inside, have) at image-1 pixels (u, v) (m, ...): > 0 where the pixel's ray lands inside
    image 2, and > 0 where the pixel has a ray at all."""
    rays, have = _rays(c1, u, v)
    d2 = np.matmul(rays.reshape(len(r), -1, 3), np.swapaxes(r, -1, -2)).reshape(rays.shape)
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
    act, last = np.arange(len(k)), np.full(len(k), np.nan)  # the edges still moving, their last estimate
    for _ in range(REFINE_STEPS):
        lo_a, hi_a, flo_a, fhi_a, side_a = lo[act], hi[act], flo[act], fhi[act], side[act]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = lo_a + (hi_a - lo_a) * flo_a / (flo_a - fhi_a)
        x = np.where(np.isfinite(x), np.clip(x, lo_a, hi_a), 0.5 * (lo_a + hi_a))
        fx = refine(k[act], u0[act] + x * du[act], v0[act] + x * dv[act])
        left = (fx > 0) == (flo_a > 0)  # the root is in [x, hi]
        lo[act], flo_a = np.where(left, x, lo_a), np.where(left, fx, flo_a)
        hi[act], fhi_a = np.where(left, hi_a, x), np.where(left, fhi_a, fx)
        # Illinois: halve the value of the end that stayed twice in a row
        fhi[act] = np.where(left & (side_a == 1), 0.5 * fhi_a, fhi_a)
        flo[act] = np.where(~left & (side_a == -1), 0.5 * flo_a, flo_a)
        side[act] = np.where(left, 1, -1)
        moving = ~(np.abs(x - last[act]) <= REFINE_TOL)  # converged: its bracket is left as it is
        last[act] = x
        act = act[moving]
        if not len(act):
            break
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
    # every grid edge once: a cell's bottom edge is the top edge of the cell below it, its right edge
    # the left edge of the cell to its right (the crossing is a function of the edge alone)
    across = _crossings(f[:, :, :-1], f[:, :, 1:], u[:, :, :-1], v[:, :, :-1], u[:, :, 1:], v[:, :, 1:], refine)
    down = _crossings(f[:, :-1, :], f[:, 1:, :], u[:, :-1, :], v[:, :-1, :], u[:, 1:, :], v[:, 1:, :], refine)
    tad = _crossings(a, d, u[:, :-1, :-1], v[:, :-1, :-1], u[:, 1:, 1:], v[:, 1:, 1:], refine)  # the diagonal
    tab, tcd = across[:, :-1], across[:, 1:]  # top and bottom edges, left to right
    tac, tbd = down[:, :, :-1], down[:, :, 1:]  # left and right edges, top to bottom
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
            return _have(c1.take(k), uu[:, None], vv[:, None])[:, 0]
    area_in = _area(inside, u, v, refine_in)
    valid = _area(have, u, v, refine_have)
    return np.where(valid > 0, area_in / np.maximum(valid, 1e-300), 0.0)
