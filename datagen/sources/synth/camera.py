"""Cameras in the synth world: equirectangular panoramas and pinhole views, rendered straight from the scene.

Positions are ENU metres (mapped with `geometry.enu_to_world`); directions follow the conventions
of `datagen.geometry`, so a pinhole view and the pipeline's crop of a panorama agree.
"""
from __future__ import annotations

import numpy as np

from datagen import DatagenError
from datagen import geometry as g
from datagen.sources.synth.raycast import near_boxes
from datagen.sources.synth.scene import Scene
from datagen.sources.synth.shade import CULL_M, shade


def _to_bgr8(col: np.ndarray) -> np.ndarray:
    return np.clip(np.round(np.clip(col, 0, 1) ** (1 / 1.15) * 255), 0, 255).astype(np.uint8)


def _render_dirs(scene, position_enu, dirs_w, pix_angle, ss, out_hw):
    """Shade world directions (h*ss, w*ss, 3) from position_enu and box-filter them to (h, w)."""
    o = g.enu_to_world(np.asarray(position_enu, float))
    if scene.room_min is None and o[1] >= 0:
        raise DatagenError(f"camera at {tuple(position_enu)} is not above the ground")
    if scene.room_min is not None and not (np.all(o > scene.room_min) and np.all(o < scene.room_max)):
        raise DatagenError(f"camera at {tuple(position_enu)} is outside the room")
    hh, ww = dirs_w.shape[:2]
    # shade in 16x16 tiles so that each culling bundle is a compact cone
    tile = (np.arange(hh)[:, None] // 16) * (-(-ww // 16)) + np.arange(ww)[None, :] // 16
    order = np.argsort(tile.ravel(), kind="stable")
    flat = dirs_w.reshape(-1, 3)[order]
    flat = flat / np.linalg.norm(flat, axis=1, keepdims=True)
    flat = np.where(np.abs(flat) < 1e-12, 1e-12, flat)
    col = np.empty_like(flat)
    col[order] = shade(scene, o, flat, pix_angle, near_boxes(scene, o, CULL_M))
    h, w = out_hw
    col = col.reshape(h, ss, w, ss, 3).mean(axis=(1, 3))
    return _to_bgr8(col)


def render_equirect(scene: Scene, position_enu, heading_deg: float = 0.0, width: int = 1024,
                    height: int = 512, supersample: int = 1) -> np.ndarray:
    """Equirectangular panorama (BGR uint8) whose centre column faces compass bearing heading_deg."""
    ss = int(supersample)
    off = (np.arange(ss) + 0.5) / ss - 0.5
    u = (np.arange(width)[:, None] + off[None, :]).reshape(-1)
    v = (np.arange(height)[:, None] + off[None, :]).reshape(-1)
    lon, lat = np.broadcast_arrays(*g.pixel_to_lonlat(u[None, :], v[:, None], width, height))
    d_p = g.lonlat_to_direction(lon, lat)
    d_w = d_p @ g.panorama_to_world(heading_deg).T
    return _render_dirs(scene, position_enu, d_w, 2 * np.pi / (width * ss), ss, (height, width))


def render_pinhole(scene: Scene, position_enu, R_c2w, width: int, height: int, fov_deg: float,
                   supersample: int = 1) -> np.ndarray:
    """Pinhole view (BGR uint8) with camera-to-world rotation R_c2w (OpenCV axes)."""
    ss = int(supersample)
    rays = g.camera_rays(width * ss, height * ss, fov_deg)
    d_w = rays @ np.asarray(R_c2w, float).T
    return _render_dirs(scene, position_enu, d_w, 1.0 / g.focal_px(width * ss, fov_deg), ss, (height, width))
