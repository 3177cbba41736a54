"""One sample's bytes -> pixels and labels, or SampleError: JPEG decode + resize, label parsing.

Everything a shard can hold that is not a valid pair sample (an undecodable JPEG, JSON that is
not JSON or nested too deep, a bin outside 0..359, a rotation that is not 9 finite numbers, an
unknown overlap class, an image whose crc32 is not the one the JSON records for its view) raises
SampleError, and only that: the decode stage skips such a sample and counts it, while any other
exception is a bug in the loader and propagates.
"""
from __future__ import annotations

import json
import math
from typing import Mapping

from dataclasses import dataclass

import cv2
import numpy as np

from datagen import DatagenError
from datagen.cameras.fields import FIELDS, perspective_fields
from datagen.geometry import NUM_BINS
from datagen.loader import letterbox
from datagen.shards.index import crc_problem
from datagen.shards.pairs import CRC_COLUMNS, OVERLAP_CODE, RUN_COLUMN
from datagen.sources.panorama import jpeg_size

BINS = ("rel_yaw_bin", "pitch1_bin", "pitch2_bin")
_REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}


class SampleError(ValueError):
    """A sample whose bytes are not a valid pair (the data's fault, not the loader's)."""


def dct_factor(height: int, width: int, size: int) -> int:
    """The largest libjpeg scale-down (1, 2, 4, 8) that still gives at least size x size pixels."""
    for k in (8, 4, 2):
        if -(-height // k) >= size and -(-width // k) >= size:
            return k
    return 1


def decode_image(data: bytes, size: int, dct: bool = True) -> np.ndarray:
    """JPEG bytes -> BGR uint8 (size, size, 3) (RGB comes with the planes).

    With `dct`, libjpeg decodes at 1/2, 1/4 or 1/8 scale (DCT scaling, as PIL's draft mode) when the
    image is at least that many times `size`: a 256 crop for 128 decodes ~25 % faster and needs no
    resize. What is left over is resized with INTER_AREA, which is all that happens without `dct`."""
    k = 1
    if dct:
        hw = jpeg_size(data)
        k = dct_factor(*hw, size) if hw else 1
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), _REDUCED[k] if k > 1 else cv2.IMREAD_COLOR)
    except cv2.error as e:  # e.g. an empty member: the data's fault
        raise SampleError(f"undecodable image ({str(e).strip().splitlines()[-1]})") from e
    if img is None:
        raise SampleError("undecodable image")
    if img.shape[0] != size or img.shape[1] != size:
        img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    return img


_FLOAT32_MAX = float(np.finfo(np.float32).max)
_NUMBER = {int, float}  # by type: True/False are not numbers here


def _bin(v) -> int | None:
    """v as a bin index, or None: an int (or integral float) in 0..NUM_BINS-1."""
    if type(v) is float and v.is_integer():  # inf and NaN are not
        v = int(v)
    return v if type(v) is int and 0 <= v < NUM_BINS else None


def _rotation(rot) -> list[float] | None:
    """rot as 9 floats, or None unless it is a list of 9 numbers finite as float32 (the batch's)."""
    if type(rot) is not list or len(rot) != 9 or not set(map(type, rot)) <= _NUMBER:
        return None
    if any(type(x) is int and abs(x) > _FLOAT32_MAX for x in rot):  # float() of a huge int overflows
        return None
    r = [float(x) for x in rot]
    ok = math.isfinite(sum(r)) and -_FLOAT32_MAX <= min(r) and max(r) <= _FLOAT32_MAX  # sum: NaN, inf
    return r if ok else None


def parse_labels(data: bytes) -> dict:
    """The batch's fields from a sample's JSON, every one checked: bins integers in 0..NUM_BINS-1
    (an integral float such as 17.0 is taken), `overlap` a class name, `rotation` 9 finite numbers
    (row-major 3x3). json.loads of the whole JSON, ~15 us for the ~900 bytes `datagen pair` writes,
    1-2 % of the loader's CPU per pair (bench/loader.py prints it): a regex that picks out the
    labels is ~2x faster but takes text that is not JSON, and one that validates JSON is slower."""
    return labels_of(load_json(data))


def load_json(data: bytes) -> dict:
    """A sample's JSON as a dict, or SampleError."""
    try:
        meta = json.loads(data)
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
        raise SampleError(f"JSON is not valid: {e}") from e
    except RecursionError:  # nested deeper than the interpreter's limit: no datagen JSON is
        raise SampleError("JSON is nested too deep") from None
    if type(meta) is not dict:
        raise SampleError(f"JSON is a {type(meta).__name__}, not an object")
    return meta


def labels_of(meta: dict) -> dict:
    """parse_labels' checks and fields, of a JSON already loaded."""
    missing = [k for k in (*BINS, "overlap", "rotation", *CRC_COLUMNS) if k not in meta]
    if missing:
        raise SampleError(f"JSON lacks {', '.join(missing)}")
    out = {k: _bin(meta[k]) for k in BINS}
    for k, v in out.items():
        if v is None:
            raise SampleError(f"{k} {meta[k]!r}: expected an integer in 0..{NUM_BINS - 1}")
    overlap = meta["overlap"]
    out["overlap"] = OVERLAP_CODE.get(overlap) if type(overlap) is str else None
    if out["overlap"] is None:
        raise SampleError(f"overlap {overlap!r}: expected one of {', '.join(OVERLAP_CODE)}")
    out["rotation"] = _rotation(meta["rotation"])
    if out["rotation"] is None:
        rot = meta["rotation"]
        what = f"{len(rot)} values" if isinstance(rot, list) else repr(rot)[:40]
        raise SampleError(f"rotation {what}: expected 9 numbers, finite as float32")
    for k in CRC_COLUMNS:  # checked against the images by decode_pair
        out[k] = meta[k]
    run = meta.get(RUN_COLUMN)
    if run is not None and type(run) is not str:
        raise SampleError(f"{RUN_COLUMN} {run!r}: expected a string")
    out[RUN_COLUMN] = run
    return out


def check_crcs(parts: Mapping[str, bytes], labels: Mapping) -> None:
    """Each image of a pair shard's sample against the crc32 its own JSON records for its view."""
    for member, name in zip(("img1.jpg", "img2.jpg"), CRC_COLUMNS):
        problem = crc_problem(parts[member], labels[name])
        if problem:
            raise SampleError(f"{member}: {problem}")


def decode_pair(key: str, parts: Mapping[str, bytes], size: int, dct: bool = True, crc: bool = True) -> dict:
    """A sample's labels and both images (BGR, size x size); SampleError for bad data. With `crc`
    each image must have the crc32 the JSON records for its view (a pair shard's sample: its images
    are checked against its own labels; the index store checks where it reads, shards.index)."""
    labels = parse_labels(parts["json"])
    if crc:
        check_crcs(parts, labels)
    return {
        **labels,
        "img1": decode_image(parts["img1.jpg"], size, dct),
        "img2": decode_image(parts["img2.jpg"], size, dct),
        "pair_id": key,
    }


def decode_pair_views(key: str, parts: Mapping[str, bytes], size: int, views: ViewOptions, dct: bool = True,
                      crc: bool = True) -> dict:
    """decode_pair with the view options (PairLoader resize=, intrinsics=, fields=): images
    letterboxed (with masks `mask1`, `mask2`) or stretched, and on request each view's K (`K1`, `K2`,
    of the image as returned) and Perspective Fields (`up1`, `latitude1`, ...), from the cameras the
    sample's JSON carries. A sample without cameras, asked for them, is a DatagenError (the dataset's
    fault, not one sample's: it needs re-pairing); a JPEG whose size is not its camera's a SampleError."""
    meta = load_json(parts["json"])
    labels = labels_of(meta)
    if crc:
        check_crcs(parts, labels)
    out = {**labels, "pair_id": key}
    for k in (1, 2):
        data = parts[f"img{k}.jpg"]
        cam = None
        if views.needs_camera:
            try:
                cam = letterbox.sample_camera(meta, k)
            except DatagenError as e:
                raise SampleError(str(e)) from None
            if cam is None:
                raise views.missing()
        if views.resize == "letterbox":
            img = _decode_full(data)
            if cam is not None and img.shape[:2] != (cam.height, cam.width):
                raise SampleError(f"img{k}.jpg is {img.shape[1]}x{img.shape[0]}, its camera {cam.width}x{cam.height}")
            out[f"img{k}"], mask = letterbox.letterbox(img, size)
            out[f"mask{k}"] = mask
            cam = letterbox.letterbox_camera(cam, size) if cam is not None else None
        else:
            if cam is not None:
                hw = jpeg_size(data)
                if hw is not None and hw != (cam.height, cam.width):
                    raise SampleError(f"img{k}.jpg is {hw[1]}x{hw[0]}, its camera {cam.width}x{cam.height}")
            out[f"img{k}"] = decode_image(data, size, dct)
            mask = None
            cam = letterbox.stretch_camera(cam, size) if cam is not None else None
        if views.intrinsics:
            out[f"K{k}"] = cam.K.astype(np.float32)
        if views.fields:
            try:
                gravity = letterbox.sample_gravity(meta, k)
            except DatagenError as e:
                raise SampleError(str(e)) from None
            if gravity is None:
                raise views.missing()
            f = perspective_fields(cam, gravity)
            up, lat = f.up.astype(np.float32), f.latitude.astype(np.float32)
            if mask is not None:
                up[~mask], lat[~mask] = np.nan, np.nan
            if "up" in views.fields:
                out[f"up{k}"] = up
            if "latitude" in views.fields:
                out[f"latitude{k}"] = lat
    return out


def _decode_full(data: bytes) -> np.ndarray:
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error as e:
        raise SampleError(f"undecodable image ({str(e).strip().splitlines()[-1]})") from e
    if img is None:
        raise SampleError("undecodable image")
    return img


@dataclass(frozen=True)
class ViewOptions:
    """PairLoader's resize=, intrinsics=, fields= (plain data: a worker gets it in its EpochSpec)."""
    resize: str = "stretch"
    intrinsics: bool = False
    fields: tuple = ()
    dataset: str = ""  # named in the error for a dataset whose samples carry no camera

    @property
    def needs_camera(self) -> bool:
        return self.intrinsics or bool(self.fields)

    @property
    def default(self) -> bool:
        return self.resize == "stretch" and not self.needs_camera

    def missing(self) -> DatagenError:
        return letterbox.missing_camera_error(self.dataset)

    @classmethod
    def checked(cls, resize, intrinsics, fields, dataset: str) -> "ViewOptions":
        if resize not in letterbox.RESIZE_MODES:
            raise DatagenError(f"resize={resize!r}: expected one of {', '.join(letterbox.RESIZE_MODES)}")
        fields = (fields,) if isinstance(fields, str) else tuple(fields or ())
        bad = [f for f in fields if f not in FIELDS]
        if bad:
            raise DatagenError(f"fields={bad[0]!r}: expected some of {', '.join(FIELDS)}")
        return cls(resize, bool(intrinsics), fields, str(dataset))
