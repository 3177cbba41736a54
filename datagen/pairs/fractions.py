"""A pair's overlap as fractions (pairs.parquet's overlap12, overlap21), and its class by them.

overlap12 is the share of view 1's pixels whose rays, turned by the pair's rotation (camera 1 ->
camera 2, the `rotation` column), land inside view 2's image; overlap21 the reverse. They come from
datagen.cameras.overlap, from the pair's own label columns (each view's camera and the rotation), so
they can never disagree with them: the exact method (Green's theorem on the clipped rectangle) for
two pinholes, the grid method for every other pair (any two lens models, each camera its own
parameters: one array call per pair of models). A function of rotation only: exact for two views
of one panorama, at infinite depth for views of two. Rows whose views carry no camera hold null.

With the angle rule (the default) they are computed for the kept pairs only, by the shuffle
(`fill_fractions`); with --overlap-by fraction the class of every candidate comes from them
(`fraction_classes`), so the draw computes them for every candidate before the cuts.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from datagen import DatagenError
from datagen import geometry as geo
from datagen.cameras.models import camera_class
from datagen.cameras.overlap import Cameras, pair_overlaps
from datagen.shards.pairs import FRACTION_COLUMNS

_CAMERA = ("camera{k}_model", "width{k}", "height{k}", "fx{k}", "fy{k}", "cx{k}", "cy{k}", "camera{k}_params")


def fraction_classes(o12: np.ndarray, o21: np.ndarray, thresholds: tuple[float, float]) -> np.ndarray:
    """The overlap class code (index into geometry.OVERLAP_CLASSES, int8) of each pair by its fractions."""
    large, none = thresholds
    lo, hi = np.minimum(o12, o21), np.maximum(o12, o21)
    codes = [geo.OVERLAP_CLASSES.index(c) for c in ("large", "small", "none")]
    return np.where(lo >= large, codes[0], np.where(hi <= none, codes[2], codes[1])).astype(np.int8)


def _numpy(col) -> np.ndarray:
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    if isinstance(col, pa.Array):
        return col.to_numpy(zero_copy_only=False)  # float, with NaN for null (int: object with None)
    return np.asarray(col)


def _models(col) -> tuple[np.ndarray, list]:
    """(code of each row's camera_model, -1 where null; the names the codes index), without a Python
    string per row."""
    if isinstance(col, (pa.Array, pa.ChunkedArray)):
        col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
        enc = pc.dictionary_encode(col)
        codes = enc.indices.fill_null(-1).to_numpy(zero_copy_only=False).astype(np.int64)
        return codes, enc.dictionary.to_pylist()
    names = sorted({m for m in col if m is not None})
    return np.array([-1 if m is None else names.index(m) for m in col], np.int64), names


def _params(col, rows: np.ndarray, n: int) -> np.ndarray:
    """(len(rows), n) camera parameters of the rows (a list column; each row has its model's n)."""
    if n == 0:  # (a pinhole's: nothing to read)
        return np.zeros((len(rows), 0))
    if isinstance(col, (pa.Array, pa.ChunkedArray)):
        col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
        sub = col.take(pa.array(rows))
        lengths = pc.fill_null(pc.list_value_length(sub), -1).to_numpy(zero_copy_only=False)
        flat = pc.list_flatten(sub).to_numpy(zero_copy_only=False)
    else:
        sub = [col[i] for i in rows]
        lengths = np.array([-1 if x is None else len(x) for x in sub])
        flat = np.array([v for x in sub if x is not None for v in x], np.float64)
    if (lengths != n).any():
        raise DatagenError(f"a camera takes {n} parameter(s), a row has {int(lengths[lengths != n][0])}")
    return np.asarray(flat, np.float64).reshape(len(rows), n)


def _rotations(col, m: int) -> np.ndarray:
    if isinstance(col, (pa.Array, pa.ChunkedArray)):
        col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
        flat = pc.list_flatten(col).to_numpy(zero_copy_only=False)
        return np.asarray(flat, np.float64).reshape(m, 3, 3)
    return np.asarray(col, np.float64).reshape(m, 3, 3)


def pair_fractions(cols: Mapping) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(overlap12, overlap21, computed) for label rows (`cols`: their camera columns and `rotation`,
    numpy or Arrow): NaN and computed False where a view has no camera. Pairs of two pinholes take
    the exact method, every other pair (any two models) the grid, a call per pair of models."""
    m = len(cols["rotation"])
    cam = [{f.format(k=""): _numpy(cols[f.format(k=k)]) for f in _CAMERA[1:-1]} for k in "12"]
    (code1, names1), (code2, names2) = (_models(cols[f"camera{k}_model"]) for k in "12")
    ok = (code1 >= 0) & (code2 >= 0)
    for c in cam:
        for n in ("width", "height", "fx", "fy", "cx", "cy"):
            # (an integer column with nulls comes out of Arrow as objects: compare them with None in one pass)
            ok &= np.not_equal(c[n], None) if c[n].dtype == object else np.isfinite(c[n].astype(np.float64))
    o12, o21 = np.full(m, np.nan), np.full(m, np.nan)
    if not ok.any():
        return o12, o21, ok
    r_all = _rotations(cols["rotation"], m)
    pair_code = np.where(ok, code1 * (len(names2) + 1) + code2, -1)
    for code in np.unique(pair_code[ok]):
        rows = np.flatnonzero(pair_code == code)
        models = names1[code // (len(names2) + 1)], names2[code % (len(names2) + 1)]
        c1, c2 = (Cameras.from_columns(model, *(c[n][rows].astype(np.int64 if n in ("width", "height") else np.float64)
                                                for n in ("width", "height", "fx", "fy", "cx", "cy")),
                                       _params(cols[f"camera{k}_params"], rows, len(camera_class(model).PARAMS)))
                  for model, c, k in zip(models, cam, "12"))
        method = "exact" if models == ("pinhole", "pinhole") else "grid"
        o12[rows], o21[rows] = pair_overlaps(c1, c2, r_all[rows], method=method)
    return o12, o21, ok


def fraction_arrays(o12: np.ndarray, o21: np.ndarray) -> list[pa.Array]:
    """The two columns as Arrow float64, null where NaN (not computed)."""
    return [pa.array(x, pa.float64(), from_pandas=True) for x in (o12, o21)]


def fill_fractions(table: pa.Table) -> pa.Table:
    """Label rows with their fraction columns filled where null (the angle rule's kept pairs: the draw
    leaves them null; rows whose views have no camera stay null)."""
    if not table.num_rows or table.column(FRACTION_COLUMNS[0]).null_count == 0:
        return table
    o12, o21, _ = pair_fractions({n: table.column(n) for n in ("rotation", *(f.format(k=k) for k in "12"
                                                                             for f in _CAMERA))})
    for name, col in zip(FRACTION_COLUMNS, fraction_arrays(o12, o21)):
        i = table.schema.get_field_index(name)
        table = table.set_column(i, table.schema.field(i), col)
    return table
