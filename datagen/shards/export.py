"""`datagen export extremerotation`: the reference code's own dataset layout.

RuojinCai/ExtremeRotation_code reads `{train,test}_pair_rotation.npy`, a pickled dict
`{i: {'img1': {'path', 'x', 'y'}, 'img2': {...}}}` loaded with `np.load(f, allow_pickle=True).item()`,
and opens `os.path.join(root, path)`. Here x = world yaw and y = pitch in radians, so that its
ground truth `M2 M1^T` (M = geometry.reference_matrix(x, y)) is our `rotation` in its frame.
Images are the view JPEGs, copied byte for byte to `OUT/<pano_id>/<view_id>.jpg`, each read by
offset and checked (shards.index.ViewReader: inside its shard, a whole JPEG, its crc32).

OUT/datagen-export.json records which dataset the export is of (its pair run's token, or without
a dataset.json the sha256 of its pairs.parquet folder, and the sha256 of its views.parquet). It is
written before the first image, so a resumed export knows its own files: a --dest holding anything
else, or part of an export of another dataset, is refused without --overwrite, and an image
already there is kept only when its crc32 is the view's.
"""
from __future__ import annotations

import io
import zlib
from dataclasses import dataclass

import numpy as np

from datagen import DatagenError, storage
from datagen.runtime import locks
from datagen.shards import manifest
from datagen.shards.index import ViewReader
from datagen.shards.layout import PAIRS_PARQUET, VIEWS_PARQUET
from datagen.shards.manifest import read_views
from datagen.shards.pairs import CRC_COLUMNS, parts_sha256, read_pairs
from datagen.shards.tar import sha256_file
from datagen.storage import atomic_write, makedirs

FORMATS = ("extremerotation",)
RECORD = "datagen-export.json"


@dataclass
class ExportSummary:
    dest: str
    pairs: dict
    images: int
    kept: int = 0  # images of a resumed export already there with the right content

    def __str__(self) -> str:
        counts = ", ".join(f"{n} {s}" for s, n in self.pairs.items())
        kept = f" ({self.kept} already there)" if self.kept else ""
        return f"exported {counts} pairs and {self.images} images{kept} to {self.dest}"


def _check_dest(dest, record: dict, overwrite: bool) -> None:
    """Refuse a --dest this export did not write (without --overwrite)."""
    there = [n for n in storage.listdir(dest) if n != storage.LOCK_NAME] if dest.is_dir() else []
    if not there or overwrite:
        return
    if RECORD not in there:
        raise DatagenError(f"{dest}: holds files not written by an export of this dataset (no {RECORD}); "
                           "choose an empty --dest, or pass --overwrite to write over them")
    old = manifest.read_json(dest / RECORD)
    if not isinstance(old, dict) or {k: old.get(k) for k in record} != record:
        raise DatagenError(f"{dest}: holds part of an export of another dataset ({RECORD} differs); choose "
                           "another --dest, or pass --overwrite to replace it")


def export_extremerotation(data_dir, dest, *, overwrite: bool = False) -> ExportSummary:
    """Write DEST/{train,test}_pair_rotation.npy and DEST/<pano_id>/<view_id>.jpg from DIR's pairs."""
    data_dir, dest = storage.local_folder(data_dir, "DIR", "export"), storage.local_folder(dest, "--dest", "export")
    return _export(data_dir, dest, overwrite)


@locks.locks_output("dest", command="export", option="--dest")
def _export(data_dir, dest, overwrite: bool) -> ExportSummary:
    pairs_path = data_dir / PAIRS_PARQUET
    if not pairs_path.exists():
        raise DatagenError(f"{pairs_path}: does not exist (run `datagen pair` first)")
    doc = manifest.check_finished(data_dir, "pair", what="export")
    pairs = read_pairs(data_dir, doc=doc, required=[
        "view1", "view2", "pano1", "pano2", "split", "world_yaw1_deg", "world_yaw2_deg",
        "pitch1_deg", "pitch2_deg", "shard", "index", *CRC_COLUMNS]).to_pydict()
    views = read_views(data_dir)
    if np.any(np.asarray(views["roll_deg"], float) != 0):
        raise DatagenError(f"{data_dir / VIEWS_PARQUET}: views with roll cannot be exported "
                           "(the reference layout has yaw and pitch only)")
    targets = [dest / f"{s}_pair_rotation.npy" for s in ("train", "test")]
    if not overwrite and any(t.exists() for t in targets):
        raise DatagenError(f"{dest}: already holds an export; pass --overwrite to replace it")
    run = (doc.get("pair") or {}).get("run")  # the pairs' identity, whichever store holds them
    record = {"format": "extremerotation", **({"pair_run": run} if run else {"pairs_sha256": parts_sha256(data_dir)}),
              "views_sha256": sha256_file(data_dir / VIEWS_PARQUET)}
    _check_dest(dest, record, overwrite)
    row_of = {v: i for i, v in enumerate(views["view_id"])}
    # pairs in manifest order (shard, then index): the reference indexes its dict 0..n-1
    order = sorted(range(len(pairs["view1"])), key=lambda k: (pairs["split"][k], pairs["shard"][k], pairs["index"][k]))
    out: dict[str, dict] = {"train": {}, "test": {}}
    used: dict[str, int] = {}
    where = str(pairs_path)
    for k in order:
        rec = {}
        for n in ("1", "2"):
            vid = pairs[f"view{n}"][k]
            i = row_of.get(vid)
            if i is None:
                raise DatagenError(f"{where}: view {vid!r} is not in views.parquet (re-run `datagen pair`)")
            pano = views["pano_id"][i]
            if pairs[f"pano{n}"][k] != pano or pairs[f"view{n}_crc32"][k] != int(views["crc32"][i]):
                raise DatagenError(f"{where}: view {vid!r} is not the one views.parquet holds (panorama or "
                                   "crc32 differs): the views changed since pairing; rerun `datagen pair`")
            storage.check_name(pano, "pano id", where)  # both become a path under --dest
            storage.check_name(f"{vid}.jpg", "view id", where)
            used[vid] = i
            rec[f"img{n}"] = {"path": f"{pano}/{vid}.jpg",
                              "x": float(np.deg2rad(pairs[f"world_yaw{n}_deg"][k])),
                              "y": float(np.deg2rad(pairs[f"pitch{n}_deg"][k]))}
        split = out[pairs["split"][k]]
        split[len(split)] = rec
    storage.refuse_link(*sorted({dest / views["pano_id"][i] for i in used.values()}))  # never write through one
    makedirs(dest)
    with atomic_write(dest / RECORD) as f:  # first: what a resumed export checks its --dest against
        f.write(manifest.json_bytes(record, indent=2) + b"\n")
    # images: grouped per view shard, read by offset and checked, written under the final name atomically
    by_shard: dict[str, list[str]] = {}
    for vid, i in used.items():
        by_shard.setdefault(views["shard"][i], []).append(vid)
    sizes = {r["path"]: int(r["size"]) for r in (doc.get("render") or {}).get("shards", [])} or None
    kept = 0
    with ViewReader(data_dir, sizes) as reader:
        for shard, vids in sorted(by_shard.items()):
            vids = sorted(vids)
            refs = [(shard, int(views["offset"][used[v]]), int(views["size"][used[v]]), int(views["crc32"][used[v]]))
                    for v in vids]
            todo = []
            for v, ref in zip(vids, refs):
                target = dest / views["pano_id"][used[v]] / f"{v}.jpg"
                if not overwrite and target.is_file() and zlib.crc32(target.read_bytes()) == ref[3]:
                    kept += 1  # a resumed export's image, its content checked
                    continue
                todo.append((target, v, ref))
            for (target, v, ref), (data, bad, lost) in zip(todo, reader.read([r for _, _, r in todo])):
                if bad or lost:
                    raise DatagenError(f"{reader.url(shard)}: view {v} at offset {ref[1]}: {bad or lost}; "
                                       "rerun datagen render")
                with atomic_write(target) as f:
                    f.write(data)
    for split, target in zip(("train", "test"), targets):
        buf = io.BytesIO()
        np.save(buf, np.array(out[split], dtype=object), allow_pickle=True)
        with atomic_write(target) as f:
            f.write(buf.getvalue())
    return ExportSummary(str(dest), {s: len(out[s]) for s in out}, len(used), kept)


def export_dataset(fmt: str, data_dir, dest, *, overwrite: bool = False) -> ExportSummary:
    if fmt != "extremerotation":
        raise DatagenError(f"unknown export format {fmt!r}: expected one of {', '.join(FORMATS)}")
    return export_extremerotation(data_dir, dest, overwrite=overwrite)
