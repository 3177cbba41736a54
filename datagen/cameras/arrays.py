"""Many cameras of one lens model as arrays (`Cameras`): what the overlap computes over, a pair at
a time per element, with no loop over cameras (each model's profile takes arrays of parameters)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from datagen import DatagenError
from datagen.cameras.base import Camera
from datagen.cameras.models import camera_class


@dataclass(frozen=True)
class Cameras:
    """Cameras of one lens model as arrays over pairs: width, height (int), fx, fy, cx, cy (float)
    of shape (m,), params (m, P) in the model's PARAMS order, and each camera's valid field
    (theta_max, r_max, bound: the model's `field_of`, (m,) each)."""
    model: str
    width: np.ndarray
    height: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    params: np.ndarray
    field: tuple = ()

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
        allowed = kind.params_ok(tuple(p.T))
        if not allowed.all():  # the model's own parameter rules, as Camera says them
            k = int(np.flatnonzero(~allowed)[0])
            raise DatagenError(f"camera {k}: {model} camera: {kind.params_problem(tuple(p[k]))}")
        field = tuple(np.broadcast_to(f, (m,)) for f in kind.field_of(tuple(p.T)))
        return cls(kind.model, w.astype(np.int64), h.astype(np.int64), fxa, fya, cxa, cya, p, field)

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
                                                                      "params")), tuple(f[idx] for f in self.field))

    def camera(self, i: int) -> Camera:
        return camera_class(self.model)(int(self.width[i]), int(self.height[i]), float(self.fx[i]),
                                        float(self.fy[i]), float(self.cx[i]), float(self.cy[i]),
                                        tuple(self.params[i].tolist()))

    def lens(self, ex: tuple) -> tuple:
        """(model class, params, field, fx, fy, cx, cy) indexed by `ex` (to broadcast with per-pair
        arrays): the arguments of the model's `rays_of` / `pixels_of`."""
        return (camera_class(self.model), tuple(self.params[:, j][ex] for j in range(self.params.shape[1])),
                tuple(f[ex] for f in self.field), self.fx[ex], self.fy[ex], self.cx[ex], self.cy[ex])


def pinhole_edges(c: Cameras) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The four half-spaces n . d >= 0 (n as its three components, each (m,)) whose intersection
    is the cone of a pinhole's image: u >= -0.5, u <= w - 0.5, v >= -0.5, v <= h - 0.5 (for z > 0)."""
    z = np.zeros_like(c.fx)
    return [(c.fx, z, c.cx + 0.5), (-c.fx, z, c.width - 0.5 - c.cx),
            (z, c.fy, c.cy + 0.5), (z, -c.fy, c.height - 0.5 - c.cy)]
