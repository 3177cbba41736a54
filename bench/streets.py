"""Synthetic camera positions for the pairing benchmarks (no side effects: imported by several)."""
from __future__ import annotations

import numpy as np


def streets(n_panos: int, rng, per_street: int = 200, spacing=(3.0, 5.0)) -> tuple[np.ndarray, np.ndarray]:
    """Positions along random walks that turn slowly (streets), scattered over a square city."""
    n_streets = -(-n_panos // per_street)
    side = np.sqrt(n_streets) * per_street * 4.0 / 3.0  # streets cross now and then
    start = rng.uniform(0, side, (n_streets, 2))
    heading = rng.uniform(0, 2 * np.pi, (n_streets, 1)) + np.cumsum(rng.normal(0, 0.05, (n_streets, per_street)), 1)
    step = rng.uniform(*spacing, (n_streets, per_street))
    xy = start[:, None, :] + np.cumsum(np.stack([np.cos(heading), np.sin(heading)], -1) * step[..., None], 1)
    xy = xy.reshape(-1, 2)[:n_panos]
    scene = np.repeat(np.arange(n_streets), per_street)[:n_panos]
    return np.c_[xy, rng.normal(0, 0.2, n_panos)], scene
