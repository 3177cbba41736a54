"""The spatial partition of the pair stage: cells of the ENU plane, packed into units.

A panorama belongs to the cell of its (east, north) position; cells are CELL_FACTOR x
max_translation wide and ordered along a Z-order curve, so a run of consecutive cells (a unit)
is a compact blob with a short border. A unit reads its own cells' views (its core) and every
view within HALO_FACTOR x max_translation of them (its halo): max_translation so that every
neighbour of a core panorama is there, twice that so that every such neighbour's own
neighbours are too (its degree sets its share of cross pairs). Without --max-translation the
cells are hash groups of panoramas and there is no halo.
"""
from __future__ import annotations

import numpy as np

from datagen.runtime.seeding import string_keys

CELL_FACTOR = 4.0   # cell width / max_translation
HALO_FACTOR = 2.0   # halo / max_translation (<= CELL_FACTOR: only the 8 neighbouring cells can be in reach)
GROUP_BITS = 16     # hash groups without positions
_OFF = np.int64(1 << 31)


def _spread(v: np.ndarray) -> np.ndarray:
    """Bits of 32-bit values moved to the even positions of 64 (for Z-order keys)."""
    x = v.astype(np.uint64) & np.uint64(0xFFFFFFFF)
    for shift, mask in ((16, 0x0000FFFF0000FFFF), (8, 0x00FF00FF00FF00FF), (4, 0x0F0F0F0F0F0F0F0F),
                        (2, 0x3333333333333333), (1, 0x5555555555555555)):
        x = (x | (x << np.uint64(shift))) & np.uint64(mask)
    return x


def zorder(cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
    """Z-order key (int64-comparable uint64) of cell coordinates."""
    return _spread(cx + _OFF) | (_spread(cy + _OFF) << np.uint64(1))


def cell_xy(east: np.ndarray, north: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    cx = np.floor(np.nan_to_num(np.asarray(east, np.float64)) / width).astype(np.int64)
    cy = np.floor(np.nan_to_num(np.asarray(north, np.float64)) / width).astype(np.int64)
    return np.clip(cx, -_OFF + 2, _OFF - 2), np.clip(cy, -_OFF + 2, _OFF - 2)


def cell_keys(cols: dict, width: float | None) -> np.ndarray:
    """Cell key (uint64) of each view: its panorama's cell, or its panorama's hash group."""
    if width is None:
        return string_keys(cols["pano_id"]) >> np.uint64(64 - GROUP_BITS)
    return zorder(*cell_xy(cols["east_m"], cols["north_m"], width))


def pack(cells: np.ndarray, counts: np.ndarray, target: int) -> np.ndarray:
    """Unit bounds: the first cell key of each unit, cells in key order, ~target views a unit."""
    order = np.argsort(cells)
    cells, counts = cells[order], counts[order]
    if not len(cells):
        return np.zeros(1, np.uint64)
    before = np.cumsum(counts) - counts
    unit = before // max(1, int(target))
    first = np.r_[True, unit[1:] != unit[:-1]]
    bounds = cells[first].astype(np.uint64)
    bounds[0] = 0
    return bounds


def unit_of(keys: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    return np.searchsorted(bounds, np.asarray(keys, np.uint64), side="right").astype(np.int64) - 1


def destinations(cols: dict, bounds: np.ndarray, width: float | None, halo: float):
    """(row, unit, core) for every view: its own unit, and each other unit whose cells lie within
    `halo` metres of it (the 8 neighbouring cells, since halo <= width)."""
    keys = cell_keys(cols, width)
    n = len(keys)
    own = unit_of(keys, bounds)
    rows, units, core = [np.arange(n)], [own], [np.ones(n, bool)]
    if width is not None and halo > 0:
        x = np.asarray(cols["east_m"], np.float64)
        y = np.asarray(cols["north_m"], np.float64)
        cx, cy = cell_xy(x, y, width)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                if dx == dy == 0:
                    continue
                x0, y0 = (cx + dx) * width, (cy + dy) * width
                ddx = np.maximum(np.maximum(x0 - x, x - (x0 + width)), 0.0)
                ddy = np.maximum(np.maximum(y0 - y, y - (y0 + width)), 0.0)
                u = unit_of(zorder(cx + dx, cy + dy), bounds)
                m = (np.hypot(ddx, ddy) <= halo) & (u != own)
                rows.append(np.flatnonzero(m))
                units.append(u[m])
                core.append(np.zeros(int(m.sum()), bool))
    r, u, c = np.concatenate(rows), np.concatenate(units), np.concatenate(core)
    _, first = np.unique(u.astype(np.int64) * (n + 1) + r, return_index=True)  # one copy per unit
    first = first[np.lexsort((r[first], u[first]))]
    return r[first], u[first], c[first]
