"""`datagen export extremerotation`: the reference code's own dataset layout.

RuojinCai/ExtremeRotation_code reads `{train,test}_pair_rotation.npy`, a pickled dict
`{i: {'img1': {'path', 'x', 'y'}, 'img2': {...}}}` loaded with `np.load(f, allow_pickle=True).item()`,
and opens `os.path.join(root, path)`. Here x = world yaw and y = pitch in radians, so that its
ground truth `M2 M1^T` (M = geometry.reference_matrix(x, y)) is our `rotation` in its frame.
Images are the view JPEGs, copied byte for byte to `OUT/<pano_id>/<view_id>.jpg`.
"""
from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagen import DatagenError, locks, storage
from datagen.shards import manifest
from datagen.shards.layout import PAIRS_PARQUET
from datagen.shards.manifest import read_views
from datagen.storage import read_ranges
from datagen.storage import atomic_write, makedirs

FORMATS = ("extremerotation",)


@dataclass
class ExportSummary:
    dest: str
    pairs: dict
    images: int

    def __str__(self) -> str:
        counts = ", ".join(f"{n} {s}" for s, n in self.pairs.items())
        return f"exported {counts} pairs and {self.images} images to {self.dest}"


def _safe_dir(name: str, where: str) -> str:
    if not name or name in (".", "..") or "/" in name or "\\" in name or "\0" in name:
        raise DatagenError(f"{where}: pano id {name!r} cannot be a folder name")
    return name


@locks.locks_output("dest", command="export", option="--dest")
def export_extremerotation(data_dir, dest, *, overwrite: bool = False) -> ExportSummary:
    """Write DEST/{train,test}_pair_rotation.npy and DEST/<pano_id>/<view_id>.jpg from DIR's pairs."""
    data_dir, dest = Path(data_dir), Path(dest)
    pairs_path = data_dir / PAIRS_PARQUET
    if not pairs_path.exists():
        raise DatagenError(f"{pairs_path}: does not exist (run `datagen pair` first)")
    pairs = manifest.read_table(pairs_path, kind="pairs", required=[
        "view1", "view2", "pano1", "pano2", "split", "world_yaw1_deg", "world_yaw2_deg",
        "pitch1_deg", "pitch2_deg", "shard", "index"]).to_pydict()
    views = read_views(data_dir)
    if np.any(np.asarray(views["roll_deg"], float) != 0):
        raise DatagenError(f"{data_dir / 'views.parquet'}: views with roll cannot be exported "
                           "(the reference layout has yaw and pitch only)")
    targets = [dest / f"{s}_pair_rotation.npy" for s in ("train", "test")]
    if not overwrite and any(t.exists() for t in targets):
        raise DatagenError(f"{dest}: already holds an export; pass --overwrite to replace it")
    row_of = {v: i for i, v in enumerate(views["view_id"])}
    # pairs in manifest order (shard, then index): the reference indexes its dict 0..n-1
    order = sorted(range(len(pairs["view1"])), key=lambda k: (pairs["split"][k], pairs["shard"][k], pairs["index"][k]))
    out: dict[str, dict] = {"train": {}, "test": {}}
    used: dict[str, int] = {}
    for k in order:
        rec = {}
        for n in ("1", "2"):
            vid = pairs[f"view{n}"][k]
            if vid not in row_of:
                raise DatagenError(f"{pairs_path}: view {vid!r} is not in views.parquet (re-run `datagen pair`)")
            used[vid] = row_of[vid]
            pano = _safe_dir(pairs[f"pano{n}"][k], str(pairs_path))
            rec[f"img{n}"] = {"path": f"{pano}/{vid}.jpg",
                              "x": float(np.deg2rad(pairs[f"world_yaw{n}_deg"][k])),
                              "y": float(np.deg2rad(pairs[f"pitch{n}_deg"][k]))}
        split = out[pairs["split"][k]]
        split[len(split)] = rec
    # images: grouped per view shard, read by offset, written under the final name atomically
    by_shard: dict[str, list[str]] = {}
    for vid, i in used.items():
        by_shard.setdefault(views["shard"][i], []).append(vid)
    storage.refuse_link(*sorted({dest / views["pano_id"][i] for i in used.values()}))  # never write through one
    makedirs(dest)
    for shard, vids in sorted(by_shard.items()):
        ranges = {v: (int(views["offset"][row_of[v]]), int(views["size"][row_of[v]])) for v in vids}
        got = read_ranges(os.fspath(data_dir / shard), list(ranges.values()))
        for v in sorted(vids):
            pano = views["pano_id"][row_of[v]]
            target = dest / pano / f"{v}.jpg"
            if target.exists() and target.stat().st_size == ranges[v][1] and not overwrite:
                continue
            with atomic_write(target) as f:
                f.write(got[ranges[v]])
    for split, target in zip(("train", "test"), targets):
        buf = io.BytesIO()
        np.save(buf, np.array(out[split], dtype=object), allow_pickle=True)
        with atomic_write(target) as f:
            f.write(buf.getvalue())
    return ExportSummary(str(dest), {s: len(out[s]) for s in out}, len(used))


def export_dataset(fmt: str, data_dir, dest, *, overwrite: bool = False) -> ExportSummary:
    if fmt != "extremerotation":
        raise DatagenError(f"unknown export format {fmt!r}: expected one of {', '.join(FORMATS)}")
    return export_extremerotation(data_dir, dest, overwrite=overwrite)
