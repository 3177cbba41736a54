"""Ray casting against a scene's boxes, ground plane or hall shell, with cone culling.

Rays are traced in bundles of BUNDLE consecutive rays: a box is tested only against the rays of
bundles whose bounding cone can reach it, which is conservative, so culling never changes a hit.
"""
from __future__ import annotations

import numpy as np

from datagen.sources.synth.scene import Scene

SKY, GROUND, SHELL = -1, -2, -3


def near_boxes(scene: Scene, pos_w: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the boxes closer than `radius` to the world point pos_w."""
    d = np.maximum(np.maximum(scene.box_min - pos_w, pos_w - scene.box_max), 0.0)
    return np.nonzero(np.linalg.norm(d, axis=1) < radius)[0]


def _slab(o, d, bmin, bmax):
    """Entry distance (inf when missed) and entry axis of rays against one box."""
    inv = 1.0 / d
    t1, t2 = (bmin - o) * inv, (bmax - o) * inv
    tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
    x, y, z = tmin[:, 0], tmin[:, 1], tmin[:, 2]
    tn = np.maximum(np.maximum(x, y), z)  # (column-wise: much faster than reductions over axis 1)
    tf = np.minimum(np.minimum(tmax[:, 0], tmax[:, 1]), tmax[:, 2])
    hit = (tn <= tf) & (tn > 1e-6)
    axis = np.where(x >= np.maximum(y, z), 0, np.where(y >= z, 1, 2))
    return np.where(hit, tn, np.inf), axis


BUNDLE = 256  # rays per bundle for culling; callers order rays so that bundles are compact tiles


def _bundles(o, d):
    """Bounding cone per run of BUNDLE consecutive rays: origin centre/radius, axis, tan of half-angle."""
    n = len(d)
    nb = -(-n // BUNDLE)
    pad = nb * BUNDLE - n
    dd = np.concatenate([d, np.repeat(d[-1:], pad, 0)]).reshape(nb, BUNDLE, 3)
    a = dd.sum(axis=1)
    a /= np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    cos_t = np.clip(np.einsum("tbj,tj->tb", dd, a).min(axis=1), -1.0, 1.0)
    tan_t = np.where(cos_t > 0.17, np.sqrt(np.maximum(1 - cos_t ** 2, 0)) / np.maximum(cos_t, 1e-9), np.inf)
    if o.ndim == 1:
        return np.broadcast_to(o, (nb, 3)), np.zeros(nb), a, tan_t
    oo = np.concatenate([o, np.repeat(o[-1:], pad, 0)]).reshape(nb, BUNDLE, 3)
    oc = oo.mean(axis=1)
    rho = np.linalg.norm(oo - oc[:, None], axis=2).max(axis=1)
    return oc, rho, a, tan_t


def bundle_candidates(bundles, n, c, r):
    """Indices of rays in bundles that may pass within r of c (conservative cone test)."""
    oc, rho, a, tan_t = bundles
    w = c - oc
    along = np.einsum("tj,tj->t", w, a)
    dp = np.sqrt(np.maximum(np.einsum("tj,tj->t", w, w) - along ** 2, 0.0))
    rr = r + rho
    ok = np.nonzero((along >= -rr) & (dp <= rr + (along + rr) * tan_t))[0]
    if len(ok) == 0:
        return ok
    idx = (ok[:, None] * BUNDLE + np.arange(BUNDLE)).ravel()
    return idx[idx < n]


def trace_boxes(scene, idx, o, d, t, obj, axis, any_hit=False):
    """Nearest box hits (updates t/obj/axis in place) or, with any_hit, a blocked mask."""
    bundles = _bundles(o, d) if len(d) else None
    blocked = np.zeros(len(d), bool) if any_hit else None
    for b in idx:
        if bundles is None:
            break
        lo, hi = scene.box_min[b], scene.box_max[b]
        sel = bundle_candidates(bundles, len(d), (lo + hi) / 2, np.linalg.norm(hi - lo) / 2)
        if any_hit:
            sel = sel[~blocked[sel]]
        if len(sel) == 0:
            continue
        tb, ab = _slab(o[sel] if o.ndim == 2 else o, d[sel], lo, hi)
        if any_hit:
            blocked[sel] |= tb < t[sel]
            continue
        better = tb < t[sel]
        s = sel[better]
        t[s], obj[s], axis[s] = tb[better], b, ab[better]
    return blocked


def trace(scene, o, d, box_idx):
    """Nearest hit of rays o + t d: distance t, object (box index, SKY, GROUND or SHELL), entry axis."""
    n = len(d)
    t = np.full(n, np.inf)
    obj = np.full(n, SKY, np.int64)
    axis = np.zeros(n, np.int64)
    if scene.room_min is None:
        down = d[:, 1] > 1e-9
        t[down] = -o[1] / d[down, 1]
        obj[down] = GROUND
        axis[down] = 1
    else:  # inside the shell: the exit face is the nearest wall/floor/ceiling
        tf = np.where(d > 0, (scene.room_max - o) / d, (scene.room_min - o) / d)
        axis[:] = tf.argmin(axis=1)
        t[:] = tf.min(axis=1)
        obj[:] = SHELL
    trace_boxes(scene, box_idx, o, d, t, obj, axis)
    return t, obj, axis
