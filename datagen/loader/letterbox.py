"""Mixed image sizes to the loader's square batches, and the camera that goes with each image.

`letterbox(img, size)`: the image resized so that its longer side is `size` (aspect kept), placed
in the middle of a size x size black image, with a mask that is True exactly on the pixels the
image covers. This is what the in-the-wild code (ExtremeRotationsInTheWild, `d_im` stage) feeds
its model: each crop centred in a zero image of the square side. The offsets are floor((size - n) / 2)
(equal to theirs whenever size - n is even, as for all of their resolutions).
`stretch(img, size)`: resized to size x size whatever its aspect (the loader's behaviour for a
square view).

`letterbox_camera` and `stretch_camera` give the intrinsics of the image each returns: pixel edges
scale with the resize (`Camera.resized`), then the letterbox shifts the principal point by the
offsets. `sample_camera(meta, k)` reads view k's camera from a pair sample's JSON (the names
`camera{k}_model`, `fx{k}`, `fy{k}`, `cx{k}`, `cy{k}`, `camera{k}_params`, `width{k}`, `height{k}`;
views.parquet's index convention for cx, cy) and `sample_gravity(meta, k)` its `gravity{k}`.
PairLoader's resize=, intrinsics=, fields= (decode.decode_pair_views) use them; docs/loader.md.
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import Mapping

import cv2
import numpy as np

from datagen import DatagenError
from datagen.cameras import Camera, camera_class

RESIZE_MODES = ("stretch", "letterbox")
CAMERA_KEYS = ("camera{k}_model", "fx{k}", "fy{k}", "cx{k}", "cy{k}", "camera{k}_params", "width{k}", "height{k}")


def letterbox_geometry(width: int, height: int, size: int) -> tuple[int, int, int, int]:
    """(new width, new height, x offset, y offset) of a width x height image letterboxed to size."""
    s = size / max(width, height)
    nw, nh = (size, max(1, round(height * s))) if width >= height else (max(1, round(width * s)), size)
    return nw, nh, (size - nw) // 2, (size - nh) // 2


def _resize(img: np.ndarray, w: int, h: int) -> np.ndarray:
    if img.shape[1] == w and img.shape[0] == h:
        return img
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)  # as decode_image resizes


def stretch(img: np.ndarray, size: int) -> np.ndarray:
    return _resize(img, size, size)


def letterbox(img: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(size x size image, its valid-pixel mask (size, size) bool) of an (h, w[, c]) image."""
    h, w = img.shape[:2]
    nw, nh, ox, oy = letterbox_geometry(w, h, size)
    out = np.zeros((size, size) + img.shape[2:], img.dtype)
    out[oy:oy + nh, ox:ox + nw] = _resize(img, nw, nh)
    mask = np.zeros((size, size), bool)
    mask[oy:oy + nh, ox:ox + nw] = True
    return out, mask


def stretch_camera(camera: Camera, size: int) -> Camera:
    return camera.resized(size, size)


def letterbox_camera(camera: Camera, size: int) -> Camera:
    """The camera of `letterbox(image of camera, size)`: resized, then offset into the square."""
    nw, nh, ox, oy = letterbox_geometry(camera.width, camera.height, size)
    c = camera.resized(nw, nh)
    return replace(c, width=int(size), height=int(size), cx=c.cx + ox, cy=c.cy + oy)


def sample_camera(meta: Mapping, k: int) -> Camera | None:
    """View k's (1 or 2) camera from a pair sample's JSON; None when the sample carries none (no
    `camera{k}_model`); DatagenError when it carries part of one or values a camera refuses."""
    keys = [key.format(k=k) for key in CAMERA_KEYS]
    if meta.get(keys[0]) is None:  # not there, or null (views.parquet without a camera for it)
        return None
    missing = [key for key in keys if key not in meta and key != f"camera{k}_params"]
    if missing:
        raise DatagenError(f"sample camera {k}: lacks {', '.join(missing)}")
    model = meta[keys[0]]
    if type(model) is not str:
        raise DatagenError(f"sample camera {k}: {keys[0]} {model!r} is not a model name")
    params = meta.get(keys[5])
    params = [] if params is None else params
    if not isinstance(params, list):
        raise DatagenError(f"sample camera {k}: {keys[5]} {params!r} is not a list")
    values = [meta[key] for key in keys[1:5]]
    if not all(type(x) in (int, float) for x in (*values, *params)):
        raise DatagenError(f"sample camera {k}: fx, fy, cx, cy and parameters must be numbers")
    w, h = meta[keys[6]], meta[keys[7]]
    if type(w) is not int or type(h) is not int:
        raise DatagenError(f"sample camera {k}: width and height must be integers, got {w!r}, {h!r}")
    return camera_class(model)(w, h, *map(float, values), tuple(map(float, params)))


def sample_gravity(meta: Mapping, k: int) -> np.ndarray | None:
    """View k's gravity (world down in camera coordinates) from a pair sample's JSON, or None."""
    g = meta.get(f"gravity{k}")
    if g is None:
        return None
    if not (isinstance(g, list) and len(g) == 3 and all(type(x) in (int, float) and math.isfinite(x) for x in g)):
        raise DatagenError(f"sample gravity{k} {g!r}: expected 3 finite numbers")
    return np.asarray(g, np.float64)


def missing_camera_error(dataset: str) -> DatagenError:
    """The one line for asking a dataset whose samples carry no camera for fields or intrinsics."""
    return DatagenError(f"{dataset}: its pair samples carry no camera (camera1_model, fx1, ...): "
                        "re-pair it with this datagen to get intrinsics or Perspective Fields")
