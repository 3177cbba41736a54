"""What the surfaces look like: facades, road and pavements, parked cars and kiosks, the hall's shell.

Each function returns the albedo (BGR in about [0, 1]) of surface points, and for glass and
windows an emission, from face coordinates in metres and the ray footprint `f`.
"""
from __future__ import annotations

import numpy as np

from datagen.sources.synth.noise import band, fbm, lattice_hash, patches, pulse
from datagen.sources.synth.scene import CAR


def face_uv(scene, p, obj, axis):
    """Horizontal and vertical face coordinates (metres) of box hits, and face width/height."""
    b = np.maximum(obj, 0)
    lo, hi = scene.box_min[b], scene.box_max[b]
    along = np.where(axis == 0, 2, 0)  # an x face runs along z, a z face along x
    rows = np.arange(len(p))
    u = p[rows, along] - lo[rows, along]
    width = hi[rows, along] - lo[rows, along]
    v = -p[:, 1]
    height = -lo[:, 1]
    return u, v, width, height


def facade_material(u, v, width, height, f, colour, prm, lit):
    """Masonry or plaster with windows, blinds and posters: (albedo, emission); `lit` dims the glass."""
    style, floor_h, sp, ww, wh, hs = (prm[:, k] for k in range(6))
    hsi = hs.astype(np.int64) % 9973
    base = colour * (1.0 + 0.6 * fbm(u, v, f, hsi, cell=2.0, octaves=6))[:, None]
    # weathering: blotchy stains with edges (blob features at several scales)
    stain = patches(u, v, f, hsi + 1, cell=1.2, level=0.12)
    base = base * (1 - 0.3 * stain)[:, None]
    # bricks (style 0) or stone blocks (style 2): mortar lines and per-block tint, both filtered
    bh = np.where(style == 0, 0.12, 0.5)
    bw = np.where(style == 0, 0.36, 1.0)
    row = np.floor(v / bh)
    uu = u + (row % 2) * bw / 2
    block = pulse(uu, bw, bw * 0.92, f) * pulse(v, bh, bh * 0.85, f)
    tint = (lattice_hash(np.floor(uu / bw), row, hs) - 0.5) * np.clip(bh / np.maximum(f, 1e-6) - 1.0, 0, 1)
    masonry = style != 1
    base = np.where(masonry[:, None], base * (0.78 + 0.22 * block)[:, None] * (1 + 0.25 * tint)[:, None], base)
    # plaster (style 1): a cornice band at every floor
    cornice = pulse(v - floor_h * 0.97, floor_h, 0.18, f) * (v > 1.0)
    base = np.where((style == 1)[:, None], base * (1 + 0.25 * cornice)[:, None], base)
    # window grid, centred on the face; the ground floor has shop windows
    ncol = np.maximum(np.floor((width - 1.0) / sp), 1)
    margin = (width - ncol * sp) / 2
    ux = u - margin
    inside_u = band(ux, 0.0, ncol * sp, f)
    nfl = np.maximum(np.floor((height - 1.0) / floor_h), 1)
    vy = v - floor_h * 0.3
    inside_v = band(v, floor_h, nfl * floor_h, f)
    win_u = pulse(ux - (sp - ww) / 2, sp, ww, f) * inside_u
    win_v = pulse(vy, floor_h, wh, f) * inside_v
    frame_u = pulse(ux - (sp - ww) / 2 + 0.1, sp, ww + 0.2, f) * inside_u
    frame_v = pulse(vy + 0.1, floor_h, wh + 0.2, f) * inside_v
    shop = band(v, 0.35, floor_h * 0.75, f) * pulse(ux - 0.3, sp * 2, sp * 2 - 0.6, f) * inside_u
    pane = np.maximum(win_u * win_v, shop)
    frame = np.clip(np.maximum(frame_u * frame_v, shop) - pane, 0, 1)
    wid = lattice_hash(np.floor(ux / sp) + 1000 * np.floor(vy / floor_h), hs, 17)
    glass = np.stack([0.30 + 0.25 * wid, 0.24 + 0.15 * wid, 0.18 + 0.1 * wid], axis=1)
    warm = (wid > 0.85)[:, None]
    glass = np.where(warm, np.array([0.45, 0.75, 0.90]), glass)
    # reflections: a vertical gradient inside each pane, plus a mullion cross
    gy = np.mod(vy, floor_h) / np.maximum(wh, 1e-3)
    glass = glass * (0.75 + 0.5 * np.clip(gy, 0, 1))[:, None]
    mull = np.maximum(pulse(ux - sp / 2 + 0.03, sp, 0.06, f), pulse(vy - wh * 0.62, floor_h, 0.06, f))
    glass = glass * (1 - 0.7 * mull)[:, None]
    # blinds drawn to a different height in every window, with slats
    wid2 = lattice_hash(np.floor(ux / sp) + 1000 * np.floor(vy / floor_h), hs, 29)
    blind = band(gy, 1.0 - wid2 * 0.9, 2.0, f / np.maximum(wh, 1e-3)) * (wid2 > 0.3)
    bcol = np.stack([0.55 + 0.35 * wid2, 0.6 + 0.3 * wid, 0.65 + 0.2 * wid2], axis=1)
    bcol = bcol * (0.8 + 0.2 * pulse(vy, 0.08, 0.06, f))[:, None]
    glass = glass * (1 - blind)[:, None] + bcol * blind[:, None]
    # posters and signs at street level, one per 1.6 m cell where the hash says so
    cell_u = np.floor(u / 1.6)
    ph = lattice_hash(cell_u, hs, 31)
    poster = band(u - cell_u * 1.6, 0.2, 1.3, f) * band(v, 0.7, 0.7 + 0.6 + 0.9 * ph, f) * (ph > 0.55)
    pcol = np.stack([lattice_hash(cell_u, hs, 37), lattice_hash(cell_u, hs, 41), lattice_hash(cell_u, hs, 43)], axis=1)
    pstripe = pulse(v * (1 + 3 * ph) + u * (ph - 0.5), 0.3, 0.15, f * (1 + 3 * ph))
    pcol = pcol * (0.5 + 0.5 * pstripe)[:, None] + 0.3 * patches(u * 3, v * 3, f * 3, hsi + 2, 0.6, 0.0)[:, None]
    base = base * (1 - poster)[:, None] + pcol * poster[:, None]
    frame_col = np.where((style == 1)[:, None], np.array([0.85, 0.85, 0.85]), np.array([0.25, 0.25, 0.28]))
    alb = base * (1 - pane - frame)[:, None] + frame_col * frame[:, None]
    # glass is barely lambertian: shown as reflected light, darker in shadow
    emit = glass * pane[:, None] * (0.55 + 0.45 * lit)[:, None]
    return alb, emit


def ground_albedo(scene, x, z, f):
    """Road with markings, kerbs and tiled pavements (street floor)."""
    xl = x - scene.center_enu[0]
    ax = np.abs(xl)
    rw = scene.road_half_m
    s = scene.seed
    asphalt = 0.32 + 0.45 * fbm(x, z, f, s + 1, cell=0.8, octaves=6)
    asphalt = asphalt + 0.1 * fbm(x, z, f, s + 2, cell=6.0, octaves=2)
    asphalt = asphalt * (1 - 0.35 * patches(x, z, f, s + 4, cell=2.5, level=0.1))  # tar repairs
    asphalt = asphalt + 0.25 * patches(x * 4, z * 4, f * 4, s + 6, cell=1.0, level=0.22)  # pale grit
    # manhole covers: one disc per 9 m cell
    mz = np.floor(z / 9.0)
    mx = (lattice_hash(mz, s, 51) - 0.5) * 2 * (rw - 1.0)
    mr = np.hypot(xl - mx, z - mz * 9.0 - 4.5)
    disc = band(mr, -1.0, 0.4, f)
    grid = 0.6 + 0.4 * pulse(xl - mx + z, 0.12, 0.06, f)
    asphalt = asphalt * (1 - disc) + 0.22 * grid * disc * (1 - band(mr, 0.33, 0.37, f) * 0.5)
    line = band(xl, -0.08, 0.08, f) * pulse(z + 1.5, 6.0, 3.0, f)
    edge = band(ax, rw - 0.45, rw - 0.3, f)
    zebra = band(np.mod(z - s % 17, 40.0), 0.0, 3.0, f) * pulse(xl + 0.25, 1.0, 0.5, f) * band(ax, 0, rw - 0.6, f)
    paint = np.clip(line + edge + zebra, 0, 1)
    road = np.stack([asphalt] * 3, axis=1) * (1 - paint)[:, None] + 0.85 * paint[:, None]
    kerb = band(ax, rw, rw + 0.25, f)
    tile = pulse(ax - rw - 0.25, 0.6, 0.56, f) * pulse(z, 0.6, 0.56, f)
    tint = (lattice_hash(np.floor((ax - rw - 0.25) / 0.6), np.floor(z / 0.6), s + 5) - 0.5) * np.clip(
        0.6 / np.maximum(f, 1e-6) - 1.0, 0, 1)
    pav = (0.55 + 0.35 * fbm(x, z, f, s + 3, cell=1.5, octaves=6)) * (0.75 + 0.25 * tile) * (1 + 0.45 * tint)
    pav = pav * (1 - 0.3 * patches(x, z, f, s + 7, cell=1.0, level=0.15))
    pav_col = np.stack([pav * 0.95, pav, pav * 1.05], axis=1)
    kerb_col = np.full((len(x), 3), 0.7)
    on_road = band(ax, -1.0, rw, f)
    return (road * on_road[:, None] + kerb_col * (kerb * (1 - on_road))[:, None]
            + pav_col * (1 - on_road - kerb * (1 - on_road)).clip(0, 1)[:, None])


def prop_albedo(u, v, f, colour, prm, mat):
    """Cars (windows, wheels) and kiosks, pillars, tables (noise, stripes)."""
    hs = prm[:, 5].astype(np.int64)
    noise = 1.0 + 0.4 * fbm(u, v, f, hs % 7919, cell=0.7, octaves=4)
    alb = colour * noise[:, None]
    car = mat == CAR
    win = band(v, prm[:, 1] * 0.6, prm[:, 1] * 0.92, f) * car
    alb = alb * (1 - win)[:, None] + np.array([0.2, 0.18, 0.16]) * win[:, None]
    stripes = pulse(v, 0.5, 0.12, f) * (~car) * (prm[:, 0] == 1)
    alb = alb * (1 - 0.5 * stripes)[:, None]
    wheel = band(v, 0.0, 0.35, f) * car
    return alb * (1 - 0.8 * wheel)[:, None]


def shell_material(scene, p, axis, normal, f):
    """Floor tiles, wall panels with windows and a coffered ceiling (the hall's shell)."""
    s = scene.seed
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    floor = normal[:, 1] < -0.5
    ceil = normal[:, 1] > 0.5
    tile = pulse(x, 0.8, 0.76, f) * pulse(z, 0.8, 0.76, f)
    chk = (np.floor(x / 0.8) + np.floor(z / 0.8)) % 2
    chk_f = np.clip(0.8 / np.maximum(f, 1e-6) - 1.0, 0, 1)
    fl = (0.55 + 0.2 * (chk - 0.5) * chk_f + 0.3 * fbm(x, z, f, s + 11, cell=0.6, octaves=5)) * (0.75 + 0.25 * tile)
    floor_col = np.stack([fl * 0.7, fl * 0.85, fl], axis=1)
    along = np.where(axis == 0, z, x)
    v = -y
    wall_n = 0.7 + 0.3 * fbm(along, v, f, s + 12, cell=1.0, octaves=5)
    panel = pulse(along, 1.2, 1.16, f)
    dado = band(v, 0.0, 1.0, f)
    wall = np.stack([wall_n * 0.75, wall_n * 0.82, wall_n * 0.85], axis=1) * (0.85 + 0.15 * panel)[:, None]
    wall = wall * (1 - 0.35 * dado)[:, None]
    win = pulse(along - 0.5, 3.0, 1.6, f) * band(v, 1.0, 2.6, f) * (axis == 0)
    mull = pulse(along - 1.27, 3.0, 0.06, f) * win
    ceil_col = (0.8 + 0.2 * pulse(x, 1.5, 1.4, f) * pulse(z, 1.5, 1.4, f))[:, None] * np.array([0.85, 0.85, 0.82])
    alb = np.where(floor[:, None], floor_col, np.where(ceil[:, None], ceil_col, wall))
    sky = np.stack([0.95 - 0.3 * np.clip(v - 1.0, 0, 1.6) / 1.6, 0.85 - 0.2 * np.clip(v - 1, 0, 1.6) / 1.6,
                    np.full_like(v, 0.7)], axis=1)
    emit = sky * (win * (1 - mull))[:, None]
    alb = alb * (1 - win)[:, None] + 0.15 * mull[:, None]
    return alb, emit
