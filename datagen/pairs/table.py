"""The pair table and its shards: label rows in final order, the Parquet table, one shard's work unit.

Rows are dicts of numpy columns: the label columns (labels.LABEL_COLUMNS) plus `shard` and
`index`, and `_row1`/`_row2` (the views-table rows of the two views, never written). A shard's
unit carries only its own rows and where each JPEG lies in the view shards, so a worker copies
bytes without reading views.parquet.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
import pyarrow as pa

from datagen import DatagenError, storage
from datagen import geometry as geo
from datagen.pairs.labels import LABEL_COLUMNS, pair_labels
from datagen.pairs.select import Selection
from datagen.shards.index import CRC_COLUMNS, RUN_COLUMN, crc_problem, sample_jsons
from datagen.shards.layout import PAIRS_DIR, SPLITS
from datagen.shards.tar import shard_name, write_shard

# pairs.parquet's columns and every sample's JSON: the labels, where the pair goes, its views' checksums
# and the pair run's token.
TABLE_COLUMNS = (*LABEL_COLUMNS, "shard", "index", *CRC_COLUMNS, RUN_COLUMN)


def build_pairs(views, sel: Selection, *, shard_size: int, seed: int, run: str = "") -> dict[str, np.ndarray]:
    """Label rows in final order (the selection's: train then test, each by order key), with
    pair_id/shard/index, the views' crc32 and the run token."""
    parts = [(split, np.flatnonzero(sel.split == code)) for code, split in enumerate(SPLITS)]
    order = np.concatenate([p[1] for p in parts]).astype(np.int64)
    rows = pair_labels(views, sel.view1[order], sel.view2[order])
    split_col, pid, shard, index = [], [], [], []
    for split, idx in parts:
        k = np.arange(len(idx))
        split_col.append(np.full(len(idx), split))
        pid.append(np.char.add(f"{split}-", np.char.zfill(k.astype(str), 8)) if len(k) else np.zeros(0, str))
        names = np.array([f"{PAIRS_DIR}/{shard_name(split, i)}" for i in range(-(-len(idx) // shard_size))])
        shard.append(names[k // shard_size])
        index.append(k % shard_size)
    rows["split"] = np.concatenate(split_col).astype(str)
    rows["pair_id"] = np.concatenate(pid).astype(str)
    rows["shard"] = np.concatenate(shard).astype(str)
    rows["index"] = np.concatenate(index).astype(np.int64)
    rows["_row1"], rows["_row2"] = sel.view1[order], sel.view2[order]
    for j in "12":
        rows[f"view{j}_crc32"] = np.asarray(views["crc32"], np.int64)[rows[f"_row{j}"]]
    rows[RUN_COLUMN] = np.full(len(order), run)
    return rows


def count_pairs(cols: Mapping[str, np.ndarray]) -> dict:
    """split -> same/cross -> overlap class -> number of pairs, from split, pano1, pano2, overlap columns."""
    same = np.asarray(cols["pano1"]) == np.asarray(cols["pano2"])
    split, overlap = np.asarray(cols["split"]), np.asarray(cols["overlap"])
    out: dict = {}
    for s in SPLITS:
        m = split == s
        out[s] = {kind: {c: int(np.sum(m & (same == (kind == "same")) & (overlap == c)))
                         for c in geo.OVERLAP_CLASSES} for kind in ("same", "cross")}
    return out


def shard_ranges(rows: Mapping[str, np.ndarray]) -> dict[str, range]:
    """shard -> its rows (rows are in shard order)."""
    sh = rows["shard"]
    cut = np.flatnonzero(np.r_[True, sh[1:] != sh[:-1], True]) if len(sh) else np.zeros(1, np.int64)
    return {str(sh[a]): range(a, b) for a, b in zip(cut[:-1], cut[1:])}


def pairs_table(rows: Mapping[str, np.ndarray]) -> pa.Table:
    cols = {}
    for name in TABLE_COLUMNS:
        v = rows[name]
        if name in ("rotation", "translation"):
            flat = np.ascontiguousarray(v, dtype=np.float64)
            offsets = np.arange(0, flat.size + 1, flat.shape[1], dtype=np.int32)
            cols[name] = pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat.reshape(-1)))
        elif v.dtype.kind in "US" or v.dtype == object:
            cols[name] = pa.array(v.astype(str), type=pa.string())
        elif v.dtype.kind in "iu":
            cols[name] = pa.array(v.astype(np.int64))
        else:
            cols[name] = pa.array(v.astype(np.float64))
    return pa.table(cols)


def shard_columns(rows: Mapping[str, np.ndarray], views: Mapping[str, np.ndarray], ks) -> dict[str, np.ndarray]:
    """One shard's work: its label columns plus where each view's JPEG lies (numpy, cheap to pickle)."""
    ks = np.arange(ks.start, ks.stop) if isinstance(ks, range) else np.asarray(ks)
    cols = {name: rows[name][ks] for name in TABLE_COLUMNS}
    for j in ("1", "2"):
        r = rows[f"_row{j}"][ks]
        cols[f"_src{j}"] = views["shard"][r]
        cols[f"_off{j}"] = np.asarray(views["offset"], np.int64)[r]
        cols[f"_size{j}"] = np.asarray(views["size"], np.int64)[r]
    return cols


def write_pair_shard(unit: tuple) -> dict:
    """One work unit: (data_dir, shard relpath, shard_columns(...)); JSON built here, in the worker."""
    data_dir, rel, cols = unit
    wanted: dict[str, list[tuple[int, int]]] = {}
    for j in ("1", "2"):
        for src, off, size in zip(cols[f"_src{j}"].tolist(), cols[f"_off{j}"].tolist(), cols[f"_size{j}"].tolist()):
            wanted.setdefault(src, []).append((off, size))
    got = {src: storage.read_ranges(storage.join(data_dir, src), r) for src, r in sorted(wanted.items())}
    src = {j: (cols[f"_src{j}"].tolist(), cols[f"_off{j}"].tolist(), cols[f"_size{j}"].tolist()) for j in "12"}
    crc = {j: cols[f"view{j}_crc32"].tolist() for j in "12"}
    out = []
    for k, (pair_id, js) in enumerate(zip(cols["pair_id"].tolist(), sample_jsons(cols, TABLE_COLUMNS))):
        img = [got[src[j][0][k]][(src[j][1][k], src[j][2][k])] for j in "12"]
        for j, data in zip("12", img):  # the driver hashed the view shards; this names the very view
            problem = crc_problem(data, crc[j][k])
            if problem:
                raise DatagenError(f"{storage.join(data_dir, src[j][0][k])}: view {cols[f'view{j}'][k]} at offset "
                                   f"{src[j][1][k]}: {problem}; rerun datagen render")
        out.append((pair_id, {"img1.jpg": img[0], "img2.jpg": img[1], "json": js}))
    info = write_shard(storage.join(data_dir, rel), out)
    return {"path": rel, "count": info.count, "size": info.size, "sha256": info.sha256}
