"""Light: the sky with sun and clouds, sun or ceiling lamps with hard shadows, ambient and fog.

`shade` turns rays into linear-ish BGR colours: trace, texture the hit, light it, fade it into
the sky's colour with distance.
"""
from __future__ import annotations

import numpy as np

from datagen.sources.synth.noise import fbm
from datagen.sources.synth.raycast import GROUND, SHELL, SKY, near_boxes, trace, trace_boxes
from datagen.sources.synth.scene import FACADE
from datagen.sources.synth.textures import face_uv, facade_material, ground_albedo, prop_albedo, shell_material

FOG_M = 100.0  # haze reaches the sky's colour at this distance ...
CULL_M = FOG_M  # ... so boxes wholly beyond it need not be traced (culling cannot show)
LAMP_M = 6.5  # reach of a ceiling lamp (room)
LAMP_CULL_M = FOG_M + LAMP_M + 1.0  # a lamp farther from the camera lights only points lost in fog


def sky_gradient(d):
    """Haze colour of unit directions d: pale at the horizon, deep blue at the zenith."""
    t = np.sqrt(np.clip(-d[:, 1], 0, 1))
    horizon, zenith = np.array([0.92, 0.86, 0.80]), np.array([0.85, 0.55, 0.30])
    return horizon * (1 - t)[:, None] + zenith * t[:, None]


def sky_colour(scene, d):
    """The sky seen along unit directions d: gradient, clouds, the sun's glow and disc."""
    el = np.clip(-d[:, 1], -1, 1)
    col = sky_gradient(d)
    # clouds on a plane 1 km up: fixed in the world like a real sky (no parallax over metres)
    k = 1.0 / np.maximum(el, 0.05)
    cu, cv = d[:, 0] * k, d[:, 2] * k
    cloud = np.clip((fbm(cu * 2.0, cv * 2.0, 0.0, scene.seed + 99, cell=1.5, octaves=5) + 0.08) * 4, 0, 1)
    cloud = cloud * np.clip(el * 6, 0, 1)
    col = col * (1 - 0.8 * cloud)[:, None] + 0.97 * (0.8 * cloud)[:, None]
    cs = d @ scene.sun_dir
    col = col + np.array([0.6, 0.8, 0.9]) * (0.25 * np.exp((cs - 1) * 60))[:, None]
    sun = np.clip((cs - np.cos(np.deg2rad(1.6))) / (np.cos(np.deg2rad(1.2)) - np.cos(np.deg2rad(1.6))), 0, 1)
    return col * (1 - sun)[:, None] + sun[:, None]


def shade(scene, o, d, pix_angle, box_idx):
    """Linear-ish BGR colour (N, 3) of rays from o (3,) along unit d (N, 3)."""
    t, obj, axis = trace(scene, o, d, box_idx)
    col = np.zeros((len(d), 3))
    sky = obj == SKY
    if sky.any():
        col[sky] = sky_colour(scene, d[sky])
    hit = np.nonzero(~sky)[0]
    if len(hit) == 0:
        return col
    dh, th, ah, oh = d[hit], t[hit], axis[hit], obj[hit]
    p = o + dh * th[:, None]
    normal = np.zeros((len(hit), 3))
    normal[np.arange(len(hit)), ah] = -np.sign(dh[np.arange(len(hit)), ah])
    cos_i = np.abs(np.einsum("ij,ij->i", normal, dh))
    f = th * pix_angle / np.maximum(cos_i, 0.2)  # footprint of the ray on the surface, metres
    # light: the sun (street) or the nearest ceiling lamps (room), with hard shadows
    po = p + normal * 1e-4
    if scene.room_min is None:
        lam = np.clip(normal @ scene.sun_dir, 0, None)
        lit = np.zeros(len(hit))
        cand = np.nonzero(lam > 0)[0]
        if len(cand):
            sd = np.broadcast_to(scene.sun_dir, (len(cand), 3)).copy()
            tt = np.full(len(cand), np.inf)
            occluders = near_boxes(scene, o, CULL_M + 40)
            blocked = trace_boxes(scene, occluders, po[cand], sd, tt, None, None, True)
            lit[cand] = (~blocked).astype(float)
        direct = 0.75 * lam * lit
        ambient = 0.42 + 0.08 * np.clip(-normal[:, 1], 0, 1)
        shadow_term = lit
    else:
        direct = np.zeros(len(hit))
        ambient = np.full(len(hit), 0.35)
        near = near_boxes(scene, o, CULL_M)
        shadow_term = np.zeros(len(hit))
        lamps = scene.lights[np.linalg.norm(scene.lights - o, axis=1) < LAMP_CULL_M]  # (a long hall has many)
        for lp in lamps:
            rel = lp - po
            dist = np.linalg.norm(rel, axis=1)
            sel = np.nonzero(dist < LAMP_M)[0]
            if len(sel) == 0:
                continue
            ld = rel[sel] / dist[sel, None]
            lam = np.clip(np.einsum("ij,ij->i", normal[sel], ld), 0, None)
            fall = lam * np.clip(1 - (dist[sel] / LAMP_M) ** 2, 0, 1) ** 2 * 1.6 / (1.0 + dist[sel] ** 2 * 0.12)
            on = np.nonzero(fall > 1e-4)[0]
            if len(on) == 0:
                continue
            s2 = sel[on]
            near_lamp = np.intersect1d(near, near_boxes(scene, lp, LAMP_M))  # only these can occlude it
            blocked = trace_boxes(scene, near_lamp, po[s2], ld[on], dist[s2].copy(), None, None, True)
            direct[s2] += fall[on] * (~blocked)
            shadow_term[s2] = np.maximum(shadow_term[s2], (~blocked) * np.clip(fall[on], 0, 1))
    emit = np.zeros((len(hit), 3))
    box = oh >= 0
    alb = np.zeros((len(hit), 3))
    if (oh == GROUND).any():
        gi = oh == GROUND
        alb[gi] = ground_albedo(scene, p[gi, 0], p[gi, 2], f[gi])
    if (oh == SHELL).any():
        si = oh == SHELL
        alb[si], emit[si] = shell_material(scene, p[si], ah[si], normal[si], f[si])
    if box.any():
        bi = np.nonzero(box)[0]
        b = oh[bi]
        u, v, width, height = face_uv(scene, p[bi], b, ah[bi])
        top = normal[bi, 1] < -0.5
        mat = scene.box_material[b]
        fac = (mat == FACADE) & ~top
        if fac.any():
            k = bi[fac]
            alb[k], emit[k] = facade_material(u[fac], v[fac], width[fac], height[fac], f[k],
                                              scene.box_colour[b[fac]], scene.box_params[b[fac]], shadow_term[k])
        other = ~fac
        if other.any():
            k = bi[other]
            uu = np.where(top[other], p[k, 0], u[other])
            vv = np.where(top[other], p[k, 2], v[other])
            alb[k] = prop_albedo(uu, vv, f[k], scene.box_colour[b[other]], scene.box_params[b[other]], mat[other])
            roof = top[other] & (mat[other] == FACADE)
            alb[k[roof]] = (0.45 + 0.4 * fbm(p[k[roof], 0], p[k[roof], 2], f[k[roof]], 5, 1.0, 4))[:, None] * 0.9
    c = alb * (ambient + direct)[:, None] + emit
    if scene.room_min is not None:  # lamps: bright discs on the ceiling
        for lp in lamps:
            q = p - lp
            disc = (np.hypot(q[:, 0], q[:, 2]) < 0.3) & (normal[:, 1] > 0.5)  # above the lamp
            c[disc] = 1.0
    fog = np.clip(th / FOG_M, 0, 1) ** 2
    c = c * (1 - fog)[:, None] + sky_gradient(dh) * fog[:, None]
    col[hit] = c
    return col
