"""Deterministic lattice hashing, value noise and box-filtered patterns for the synth textures.

Every function takes the ray footprint `f` (metres on the surface) and fades detail finer than it,
so textures are band-limited at any distance and do not alias.
"""
from __future__ import annotations

import numpy as np

_C1, _C2, _C3 = np.uint32(0x9E3779B1), np.uint32(0x85EBCA77), np.uint32(0xC2B2AE3D)


def _u32(a) -> np.ndarray:
    return np.asarray(a).astype(np.int64).astype(np.uint32)


def _mix(h: np.ndarray) -> np.ndarray:
    """uint32 avalanche -> float32 uniform in [0, 1)."""
    h = h ^ (h >> np.uint32(15))
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def lattice_hash(ix, iy, seed) -> np.ndarray:
    """Uniform [0, 1) per integer lattice point (ix, iy) and seed."""
    with np.errstate(over="ignore"):
        return _mix(_u32(ix) * _C1 + _u32(iy) * _C2 + _u32(seed) * _C3)


def value_noise(x, y, seed) -> np.ndarray:
    """Smoothly interpolated lattice_hash: value noise in [0, 1) with unit cells."""
    fx0, fy0 = np.floor(x), np.floor(y)
    fx, fy = (x - fx0).astype(np.float32), (y - fy0).astype(np.float32)
    sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    with np.errstate(over="ignore"):
        hx = _u32(fx0) * _C1
        hy = _u32(fy0) * _C2 + _u32(seed) * _C3
        a, b = _mix(hx + hy), _mix(hx + _C1 + hy)
        c, d = _mix(hx + hy + _C2), _mix(hx + _C1 + hy + _C2)
    top = a + (b - a) * sx
    return top + (c + (d - c) * sx - top) * sy


def fbm(x, y, f, seed, cell=1.0, octaves=4) -> np.ndarray:
    """Fractal value noise around 0 (about +-0.5); octaves finer than the footprint f fade out."""
    out = np.zeros(np.shape(x), np.float32)
    amp = 0.5
    f = np.maximum(f, 1e-6)
    for k in range(octaves):
        fade = np.clip(cell / f / 2.0 - 1.0, 0.0, 1.0).astype(np.float32)
        if not fade.any():
            break  # finer octaves are all below the footprint too
        out += np.float32(amp) * fade * (value_noise(x / cell, y / cell, seed + 7919 * k) - np.float32(0.5))
        cell, amp = cell / 2.0, amp * 0.6
    return out.astype(np.float64)


def patches(x, y, f, seed, cell, level) -> np.ndarray:
    """Blotches in [0, 1]: noise above `level`, with edges as sharp as the footprint allows."""
    n = fbm(x, y, f, seed, cell=cell, octaves=4)
    soft = np.maximum(0.02, 0.5 * f / cell)
    return np.clip((n - level) / soft, 0.0, 1.0)


def pulse(x, period, width, f) -> np.ndarray:
    """Box-filtered pulse train: fraction of [x - f/2, x + f/2] inside [k p, k p + width)."""
    f = np.maximum(f, 1e-5)

    def integral(t):
        k = np.floor(t / period)
        return k * width + np.clip(t - k * period, 0.0, width)
    return (integral(x + f / 2) - integral(x - f / 2)) / f


def band(x, lo, hi, f) -> np.ndarray:
    """Box-filtered indicator of lo <= x < hi."""
    f = np.maximum(f, 1e-5)
    return np.clip((np.minimum(x + f / 2, hi) - np.maximum(x - f / 2, lo)) / f, 0.0, 1.0)
