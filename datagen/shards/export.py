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
from datagen.shards.pairs import CRC_COLUMNS, FRACTION_COLUMNS, parts_sha256, read_pairs
from datagen.shards.tar import sha256_file
from datagen.storage import atomic_write, makedirs

FORMATS = ("extremerotation", "extremerotation-wild", "calibration")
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


def _pairs_and_views(data_dir, required: list[str]) -> tuple[dict, dict, dict, list[int], str]:
    """DIR's finished pairs (with `required` columns), its views, and the pairs' manifest order
    (split, shard, index: the reference indexes its dict 0..n-1)."""
    pairs_path = data_dir / PAIRS_PARQUET
    if not pairs_path.exists():
        raise DatagenError(f"{pairs_path}: does not exist (run `datagen pair` first)")
    doc = manifest.check_finished(data_dir, "pair", what="export")
    pairs = read_pairs(data_dir, doc=doc, required=[
        "view1", "view2", "pano1", "pano2", "split", "world_yaw1_deg", "world_yaw2_deg",
        "pitch1_deg", "pitch2_deg", "shard", "index", *CRC_COLUMNS, *required]).to_pydict()
    views = read_views(data_dir)
    order = sorted(range(len(pairs["view1"])), key=lambda k: (pairs["split"][k], pairs["shard"][k], pairs["index"][k]))
    return doc, pairs, views, order, str(pairs_path)


def _view_rows(pairs: dict, views: dict, order: list[int], where: str) -> tuple[dict, dict]:
    """Each pair's views as views.parquet rows ({"1": rows, "2": rows} in `order`) and the views used
    ({view_id: row}); a view missing, or not the one paired (panorama or crc32), or whose ids cannot
    be a path under --dest, is one line."""
    row_of = {v: i for i, v in enumerate(views["view_id"])}
    rows: dict[str, list[int]] = {"1": [], "2": []}
    used: dict[str, int] = {}
    for k in order:
        for n in ("1", "2"):
            vid = pairs[f"view{n}"][k]
            i = row_of.get(vid)
            if i is None:
                raise DatagenError(f"{where}: view {vid!r} is not in views.parquet (re-run `datagen pair`)")
            if pairs[f"pano{n}"][k] != views["pano_id"][i] or pairs[f"view{n}_crc32"][k] != int(views["crc32"][i]):
                raise DatagenError(f"{where}: view {vid!r} is not the one views.parquet holds (panorama or "
                                   "crc32 differs): the views changed since pairing; rerun `datagen pair`")
            storage.check_name(views["pano_id"][i], "pano id", where)  # both become a path under --dest
            storage.check_name(f"{vid}.jpg", "view id", where)
            used[vid] = i
            rows[n].append(i)
    return rows, used


def _record(fmt: str, data_dir, doc: dict) -> dict:
    """What an export is of: its pair run's token (or the parts' sha256) and views.parquet's sha256."""
    run = (doc.get("pair") or {}).get("run")  # the pairs' identity, whichever store holds them
    return {"format": fmt, **({"pair_run": run} if run else {"pairs_sha256": parts_sha256(data_dir)}),
            "views_sha256": sha256_file(data_dir / VIEWS_PARQUET)}


def _save_splits(out: dict, targets) -> None:
    """The pickled {i: pair} dicts the reference codes load; written last, so their presence means
    a finished export."""
    for split, target in zip(("train", "test"), targets):
        buf = io.BytesIO()
        np.save(buf, np.array(out[split], dtype=object), allow_pickle=True)
        with atomic_write(target) as f:
            f.write(buf.getvalue())


@locks.locks_output("dest", command="export", option="--dest")
def _export(data_dir, dest, overwrite: bool) -> ExportSummary:
    doc, pairs, views, order, where = _pairs_and_views(data_dir, [])
    if np.any(np.asarray(views["roll_deg"], float) != 0):
        raise DatagenError(f"{data_dir / VIEWS_PARQUET}: views with roll cannot be exported "
                           "(the reference layout has yaw and pitch only)")
    targets = [dest / f"{s}_pair_rotation.npy" for s in ("train", "test")]
    rows, used = _view_rows(pairs, views, order, where)
    out: dict[str, dict] = {"train": {}, "test": {}}
    for j, k in enumerate(order):
        rec = {}
        for n in ("1", "2"):
            i = rows[n][j]
            rec[f"img{n}"] = {"path": f"{views['pano_id'][i]}/{views['view_id'][i]}.jpg",
                              "x": float(np.deg2rad(pairs[f"world_yaw{n}_deg"][k])),
                              "y": float(np.deg2rad(pairs[f"pitch{n}_deg"][k]))}
        split = out[pairs["split"][k]]
        split[len(split)] = rec
    _start(dest, _record("extremerotation", data_dir, doc), targets, used, views, overwrite)
    kept = _copy_images(data_dir, dest, doc, views, used, overwrite)
    _save_splits(out, targets)
    return ExportSummary(str(dest), {s: len(out[s]) for s in out}, len(used), kept)


def export_dataset(fmt: str, data_dir, dest, *, overwrite: bool = False) -> ExportSummary:
    if fmt not in FORMATS:
        raise DatagenError(f"unknown export format {fmt!r}: expected one of {', '.join(FORMATS)}")
    fn = {"extremerotation": export_extremerotation, "extremerotation-wild": export_extremerotation_wild,
          "calibration": export_calibration}[fmt]
    return fn(data_dir, dest, overwrite=overwrite)


# --- shared by the exports below: the views' cameras and their images ---

CAMERA_COLUMNS = ("camera_model", "width", "height", "fx", "fy", "cx", "cy", "camera_params", "fov_deg",
                  "vfov_deg", "gravity")


def _need_cameras(data_dir, views: dict, fmt: str) -> None:
    missing = [c for c in CAMERA_COLUMNS if c not in views]
    if missing:
        raise DatagenError(f"{data_dir / VIEWS_PARQUET}: no {', '.join(missing)} column(s) (rendered before views "
                           f"recorded their cameras): the {fmt} export needs them; rerun `datagen render`")


def _copy_images(data_dir, dest, doc: dict, views: dict, used: dict, overwrite: bool) -> int:
    """Copy the views `used` ({view_id: row}) to DEST/<pano_id>/<view_id>.jpg, each read by offset
    and crc-checked (ViewReader), written atomically; an image already there with the view's crc32
    is kept (a resumed export). Returns how many were kept."""
    by_shard: dict[str, list[str]] = {}
    for vid, i in used.items():
        by_shard.setdefault(views["shard"][i], []).append(vid)
    sizes = {r["path"]: int(r["size"]) for r in (doc.get("render") or {}).get("shards", [])} or None
    kept = 0
    with ViewReader(data_dir, sizes) as reader:
        for shard, vids in sorted(by_shard.items()):
            todo = []
            for v in sorted(vids):
                i = used[v]
                crc = int(views["crc32"][i])
                ref = (shard, int(views["offset"][i]), int(views["size"][i]), crc)
                target = dest / views["pano_id"][i] / f"{v}.jpg"
                if not overwrite and target.is_file() and zlib.crc32(target.read_bytes()) == crc:
                    kept += 1
                    continue
                todo.append((target, v, ref))
            for (target, v, ref), (data, bad, lost) in zip(todo, reader.read([r for _, _, r in todo])):
                if bad or lost:
                    raise DatagenError(f"{reader.url(shard)}: view {v} at offset {ref[1]}: {bad or lost}; "
                                       "rerun datagen render")
                with atomic_write(target) as f:
                    f.write(data)
    return kept


def _start(dest, record: dict, targets, used: dict, views: dict, overwrite: bool) -> None:
    """Refuse a --dest that is not ours, then write the record first (what a resume checks)."""
    if not overwrite and any(t.exists() for t in targets):
        raise DatagenError(f"{dest}: already holds an export; pass --overwrite to replace it")
    _check_dest(dest, record, overwrite=overwrite)
    storage.refuse_link(*sorted({dest / views["pano_id"][i] for i in used.values()}))
    makedirs(dest)
    with atomic_write(dest / RECORD) as f:
        f.write(manifest.json_bytes(record, indent=2) + b"\n")


# --- `datagen export extremerotation-wild` ---

WILD = "extremerotation-wild (TAU-VAILab/ExtremeRotationsInTheWild)"


def export_extremerotation_wild(data_dir, dest, *, overwrite: bool = False) -> ExportSummary:
    """DEST/{train,test}_pair_rotation.npy and DEST/<pano_id>/<view_id>.jpg for the in-the-wild code.

    Its datasets/pairwise_dataloader.py (data_type "panorama", stages 90_fov and d_fov) reads a
    pickled dict {i: {'img1': {'path', 'x', 'y', 'fov'}, 'img2': {...}, 'overlap_amount'}} with
    np.load(..., allow_pickle=True).item(), opens os.path.join(root, path), takes fov in radians
    (np.rad2deg), and forms the ground truth M2 M1^T from x, y exactly as RuojinCai's code does
    (see export_extremerotation). Its evaluation compares overlap_amount with the strings "large",
    "small", "none": it is the pair's `overlap` class from pairs.parquet. Beside it each pair has
    `overlap_fraction_12` / `overlap_fraction_21` (pairs.parquet's overlap12 / overlap21, computed here
    for pairs paired before those columns: the share of image 1 whose rays fall in image 2, and the
    reverse, exact for pinholes; keys that loader does not read).

    What its format cannot say is refused: roll (x, y have none), lenses other than pinhole (its
    d_fov crop builds a pinhole from fov), non-square images (its crop reads `W, H, C = image.shape`
    and pads to (H, W): square only; fov is then both the vertical and the horizontal one),
    fx != fy or an off-centre principal point (its intrinsics are fl, fl, the image centre)."""
    data_dir, dest = storage.local_folder(data_dir, "DIR", "export"), storage.local_folder(dest, "--dest", "export")
    return _export_wild(data_dir, dest, overwrite)


def _check_wild_views(path, views: dict, rows: np.ndarray) -> None:
    """One line naming the first view the in-the-wild format cannot express."""
    rows = np.asarray(rows, np.int64)
    w, h = views["width"][rows].astype(np.int64), views["height"][rows].astype(np.int64)
    fx, fy = views["fx"][rows].astype(float), views["fy"][rows].astype(float)
    cx, cy = views["cx"][rows].astype(float), views["cy"][rows].astype(float)
    checks = [
        (views["roll_deg"][rows].astype(float) != 0, "has roll {roll_deg}° (its x, y are yaw and pitch only)"),
        (views["camera_model"][rows] != "pinhole", "is a {camera_model} camera (its crop assumes a pinhole)"),
        (w != h, "is {width}x{height} (its d_fov crop reads square images only)"),
        (~np.isclose(fx, fy, rtol=1e-12, atol=0), "has fx {fx} != fy {fy} (its intrinsics have one focal length)"),
        ((np.abs(cx - (w - 1) / 2) > 1e-9) | (np.abs(cy - (h - 1) / 2) > 1e-9),
         "has its principal point ({cx}, {cy}) off the image centre"),
    ]
    for bad, what in checks:
        if bad.any():
            i = int(rows[np.flatnonzero(bad)[0]])
            vals = {k: views[k][i] for k in ("roll_deg", "camera_model", "width", "height", "fx", "fy", "cx", "cy")}
            raise DatagenError(f"{path}: view {views['view_id'][i]} " + what.format(**vals)
                               + f": the {WILD} layout cannot express it")


def _wild_fractions(pairs: dict, views: dict, order: list[int], r1: np.ndarray, r2: np.ndarray):
    """Each pair's (overlap12, overlap21): pairs.parquet's columns where it has them (every pinhole pair
    paired since they exist), else computed here as the pair stage computes them (datagen.pairs.fractions)."""
    if all(pairs.get(c) is not None and all(pairs[c][k] is not None for k in order) for c in FRACTION_COLUMNS):
        return tuple(np.asarray([pairs[c][k] for k in order], np.float64) for c in FRACTION_COLUMNS)
    from datagen.cameras.overlap import Cameras, pair_overlaps  # here only: the other exports need no lens code
    cams = [Cameras.from_columns("pinhole", views["width"][r].astype(np.int64), views["height"][r].astype(np.int64),
                                 views["fx"][r], views["fy"][r], views["cx"][r], views["cy"][r]) for r in (r1, r2)]
    r_rel = np.asarray([pairs["rotation"][k] for k in order], np.float64).reshape(-1, 3, 3)
    return pair_overlaps(cams[0], cams[1], r_rel, method="exact") if order else (np.zeros(0), np.zeros(0))


@locks.locks_output("dest", command="export", option="--dest")
def _export_wild(data_dir, dest, overwrite: bool) -> ExportSummary:
    doc, pairs, views, order, where = _pairs_and_views(data_dir, ["rotation", "overlap"])
    _need_cameras(data_dir, views, WILD)
    rows, used = _view_rows(pairs, views, order, where)
    for k in order:
        if pairs["overlap"][k] not in ("large", "small", "none"):
            raise DatagenError(f"{where}: pair {k} has overlap {pairs['overlap'][k]!r}: expected large, small or none")
    _check_wild_views(data_dir / VIEWS_PARQUET, views, np.asarray(rows["1"] + rows["2"], np.int64))
    r1, r2 = (np.asarray(rows[n], np.int64) for n in ("1", "2"))
    f12, f21 = _wild_fractions(pairs, views, order, r1, r2)
    out: dict[str, dict] = {"train": {}, "test": {}}
    for j, k in enumerate(order):
        rec = {}
        for n, r in (("1", r1), ("2", r2)):
            i = int(r[j])
            rec[f"img{n}"] = {"path": f"{views['pano_id'][i]}/{views['view_id'][i]}.jpg",
                              "x": float(np.deg2rad(pairs[f"world_yaw{n}_deg"][k])),
                              "y": float(np.deg2rad(pairs[f"pitch{n}_deg"][k])),
                              "fov": float(np.deg2rad(views["vfov_deg"][i]))}
        rec["overlap_amount"] = str(pairs["overlap"][k])
        rec["overlap_fraction_12"], rec["overlap_fraction_21"] = float(f12[j]), float(f21[j])
        split = out[pairs["split"][k]]
        split[len(split)] = rec
    targets = [dest / f"{s}_pair_rotation.npy" for s in ("train", "test")]
    _start(dest, _record("extremerotation-wild", data_dir, doc), targets, used, views, overwrite)
    kept = _copy_images(data_dir, dest, doc, views, used, overwrite)
    _save_splits(out, targets)
    return ExportSummary(str(dest), {s: len(out[s]) for s in out}, len(used), kept)


# --- `datagen export calibration` ---

CALIBRATION_CSV = "calibration.csv"
CALIBRATION_FIELDS = ("image", "view_id", "width", "height", "roll_deg", "pitch_deg", "vfov_deg", "hfov_deg",
                      "camera_model", "fx", "fy", "cx", "cy", "params", "gravity_x", "gravity_y", "gravity_z")


@dataclass
class CalibrationSummary:
    dest: str
    images: int
    kept: int = 0

    def __str__(self) -> str:
        kept = f" ({self.kept} already there)" if self.kept else ""
        return f"exported {self.images} images{kept} and {CALIBRATION_CSV} to {self.dest}"


def export_calibration(data_dir, dest, *, overwrite: bool = False) -> CalibrationSummary:
    """DEST/calibration.csv (one row per view: CALIBRATION_FIELDS) and DEST/<pano_id>/<view_id>.jpg.

    CSV, since calibration code (GeoCalib, AnyCalib, Perspective Fields) reads images plus a table
    with the standard library or pandas; floats are written as Python's repr, which reads back to the
    same float64. `params` is the model's parameters in its order, space-separated (empty for a
    pinhole); cx, cy in views.parquet's convention (pixel centres at integers); gravity is the
    world's down direction in camera coordinates (OpenCV axes)."""
    data_dir, dest = storage.local_folder(data_dir, "DIR", "export"), storage.local_folder(dest, "--dest", "export")
    return _export_calibration(data_dir, dest, overwrite)


@locks.locks_output("dest", command="export", option="--dest")
def _export_calibration(data_dir, dest, overwrite: bool) -> CalibrationSummary:
    import csv

    doc = manifest.check_finished(data_dir, "render", what="export")
    views = read_views(data_dir)
    _need_cameras(data_dir, views, "calibration")
    where = str(data_dir / VIEWS_PARQUET)
    used: dict[str, int] = {}
    text = io.StringIO()
    w = csv.writer(text, lineterminator="\n")
    w.writerow(CALIBRATION_FIELDS)
    fl = lambda x: repr(float(x))  # noqa: E731  (round-trips exactly)
    for i, vid in enumerate(views["view_id"]):
        pano = views["pano_id"][i]
        storage.check_name(pano, "pano id", where)
        name = f"{vid}.jpg"
        storage.check_name(name, "view id", where)
        used[str(vid)] = i
        g = np.asarray(views["gravity"][i], float)
        w.writerow([f"{pano}/{vid}.jpg", vid, int(views["width"][i]), int(views["height"][i]),
                    fl(views["roll_deg"][i]), fl(views["pitch_deg"][i]), fl(views["vfov_deg"][i]),
                    fl(views["fov_deg"][i]), views["camera_model"][i], fl(views["fx"][i]), fl(views["fy"][i]),
                    fl(views["cx"][i]), fl(views["cy"][i]),
                    " ".join(fl(p) for p in np.asarray(views["camera_params"][i], float)), *(fl(x) for x in g)])
    record = {"format": "calibration", "views_sha256": sha256_file(data_dir / VIEWS_PARQUET)}
    target = dest / CALIBRATION_CSV
    _start(dest, record, [target], used, views, overwrite)
    kept = _copy_images(data_dir, dest, doc, views, used, overwrite)
    with atomic_write(target) as f:  # last: its presence means a finished export
        f.write(text.getvalue().encode())
    return CalibrationSummary(str(dest), len(used), kept)
