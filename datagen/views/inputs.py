"""What `datagen render` checks before it writes anything: parameters, the output folder's place,
and every panorama's header (type, 2:1, size limits)."""
from __future__ import annotations

import math
import os
import posixpath
from pathlib import Path

import numpy as np

from datagen import DatagenError, storage
from datagen.runtime import seeding
from datagen.sources.catalog import Catalog, Panorama
from datagen.sources.panorama import check_resolution, probe_panorama
from datagen.views.draws import ViewSpec, check_view_params


def check_number(name, value, *, integer=False, lo=None, hi=None, lo_open=False, hi_open=False):
    kind = "an integer" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise DatagenError(f"{name} must be {kind}, got {value!r}")
    if integer and float(value) != int(value):
        raise DatagenError(f"{name} must be {kind}, got {value!r}")
    v = int(value) if integer else float(value)
    if not math.isfinite(v):
        raise DatagenError(f"{name} must be finite, got {value!r}")
    bad_lo = lo is not None and (v <= lo if lo_open else v < lo)
    bad_hi = hi is not None and (v >= hi if hi_open else v > hi)
    if bad_lo or bad_hi:
        lb = "(" if lo_open else "["
        rb = ")" if hi_open else "]"
        rng = f"{lb}{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}{rb}"
        raise DatagenError(f"{name} {v:g} is outside {rng}")
    return v


def check_params(*, views_per_pano, size, fov, pitch_min, pitch_max, seed, quality, panos_per_shard,
                 yaw=None, pitch=None, roll=0.0, fov_axis="horizontal", fov_kind="image", aspect=1.0,
                 portrait=0.0, lens="pinhole", lens_params=None, lens_fit="fill") -> dict:
    """Validated data parameters (the ones recorded in dataset.json and compared on reruns).

    fov, yaw, pitch, roll, aspect and the lens parameters are numbers or distributions
    (`datagen.views.distributions`); they are recorded as canonical text (numbers stay numbers)."""
    fov, roll, aspect = (_number_text(v) for v in (fov, roll, aspect))
    p = {"views_per_pano": check_number("views-per-pano", views_per_pano, integer=True, lo=1),
         "size": check_number("size", size, integer=True, lo=8, hi=8192),
         "fov": fov,
         "pitch_min": check_number("pitch-min", pitch_min, lo=-90.0, hi=90.0),
         "pitch_max": check_number("pitch-max", pitch_max, lo=-90.0, hi=90.0),
         "seed": seeding.check_seed(seed),
         "quality": check_number("quality", quality, integer=True, lo=1, hi=100),
         "panos_per_shard": check_number("panos-per-shard", panos_per_shard, integer=True, lo=1)}
    if p["pitch_min"] > p["pitch_max"]:
        raise DatagenError(f"pitch range [{p['pitch_min']:g}, {p['pitch_max']:g}]: pitch-min is above pitch-max")
    if isinstance(fov, (int, float)) and not isinstance(fov, bool) and lens == "pinhole" and fov_kind == "image":
        p["fov"] = check_number("fov", fov, lo=0.0, hi=180.0, lo_open=True, hi_open=True)
    p.update(yaw=yaw, pitch=pitch, roll=roll, fov_axis=fov_axis, fov_kind=fov_kind, aspect=aspect,
             portrait=portrait, lens=lens, lens_params=lens_params, lens_fit=lens_fit)
    p.update(check_view_params(p))
    return p


def _number_text(value):
    """A plain number given as text (the command line's) as a float; anything else unchanged."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            pass
    return value


def map_io(fn, items: list, paths: list[str]) -> list:
    """fn over items, in order; in threads when their paths are URLs (each read a round trip)."""
    if not any(storage.is_url(p) for p in paths):
        return [fn(i) for i in items]
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(16) as pool:
        return list(pool.map(fn, items))


def _probe(p: Panorama, params: dict, allow_small: bool) -> str | None:
    """Why a panorama's header is refused, or None (a header read only: no decoding)."""
    try:
        head = probe_panorama(p.path)
        if not allow_small:
            check_resolution(p.path, head.width, head.height, params["size"],
                             ViewSpec.from_params(params).fov.support[1])
    except DatagenError as e:
        return str(e)
    return None


def check_headers(catalog: Catalog, params: dict, on_error: str, allow_small: bool) -> dict[str, str]:
    """Every panorama's header, before anything is written: the first bad one fails the run, or with
    --on-error skip all bad ones are returned (pano_id -> reason) to be skipped and listed."""
    panos = catalog.panoramas
    reasons = map_io(lambda p: _probe(p, params, allow_small), panos, [p.path for p in panos])
    bad = {p.pano_id: r for p, r in zip(catalog.panoramas, reasons) if r}
    if bad and on_error != "skip":
        raise DatagenError(next(iter(bad.values())))
    return bad


def check_out_outside_panoramas(out, catalog: Catalog) -> None:
    """--out must not be a folder that holds panoramas (outputs would mix with the inputs, and a
    folder catalog would pick up images written there, e.g. a stats.png), nor lie inside the
    panorama folder given as --panoramas. (Beside the images of a catalog, e.g. a sub-folder of
    the folder holding the catalog and its images, is fine.)"""
    url = storage.is_url(str(out))
    dirname = posixpath.dirname if url else os.path.dirname
    norm = (lambda f: f.rstrip("/")) if url else (lambda f: str(Path(f).resolve()))
    target = norm(str(out))
    holding = {norm(f) for f in {dirname(p.path) for p in catalog.panoramas}}
    if catalog.kind in ("folder", "embedded"):
        holding.add(norm(str(catalog.source)))
    if target in holding:
        raise DatagenError(f"--out {out}: is the panorama folder {target}; choose a folder outside it")
    if catalog.kind in ("folder", "embedded"):
        folder, cur, prev = norm(str(catalog.source)), target, None
        while cur != prev:
            if cur == folder:
                raise DatagenError(f"--out {out}: is inside the panorama folder {folder}; choose a folder "
                                   f"outside it")
            cur, prev = dirname(cur), cur
