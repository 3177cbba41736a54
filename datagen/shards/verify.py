"""`datagen verify DIR`: prove a dataset complete and intact against its manifests.

Opens every shard under views/ and pairs/ and checks it against views.parquet / pairs.parquet and
the per-shard records in dataset.json (size, sample count, sha256 taken at write time): every
manifest row has its sample, at the recorded offset and size, every member starts and ends like a
JPEG and has its crc32 (views.parquet's for a view, its sample JSON's for a pair's image), and no
shard is missing, extra, truncated or altered. `deep` also decodes every image.
Works on local folders and fsspec URLs alike.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from datagen import FORMAT_VERSION, DatagenError
from datagen import storage
from datagen.shards.index import crc_problem
from datagen.shards.layout import DATASET_JSON, PAIR_MEMBERS, PAIRS_PARQUET, VIEWS_PARQUET
from datagen.shards import manifest
from datagen.shards.manifest import check_table_version
from datagen.shards.order import ALPHA as ORDER_ALPHA, order_report
from datagen.shards.pairs import CRC_COLUMNS, verify_parts
from datagen.shards.tar import TarError, tar_members

SOI, EOI = b"\xff\xd8", b"\xff\xd9"


@dataclass
class Report:
    root: str
    problems: list[str] = field(default_factory=list)   # each: "where: what is wrong"
    warnings: list[str] = field(default_factory=list)   # harmless (e.g. a killed run's temporary file)
    shards: int = 0
    samples: int = 0
    images: int = 0
    decoded: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems

    def bad(self, where: str, what: str) -> None:
        self.problems.append(f"{where}: {what}")

    def __str__(self) -> str:
        head = (f"{'OK' if self.ok else 'FAILED'}: {self.root}: {self.shards} shard(s), {self.samples} sample(s), "
                f"{self.images} JPEG(s) checked" + (f", {self.decoded} decoded" if self.decoded else ""))
        lines = [head]
        if self.problems:
            lines.append(f"{len(self.problems)} problem(s):")
            lines += [f"  {p}" for p in self.problems]
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


# --- reading ---

def _table(path: str, kind: str) -> pa.Table:
    try:
        table = pq.read_table(io.BytesIO(storage.read_bytes(path)), use_threads=False)
    except pa.ArrowException as e:
        raise DatagenError(f"{path}: unreadable Parquet: {e}") from e
    check_table_version(path, table, kind=kind)
    return table


def _members(data: bytes) -> tuple[dict[str, tuple[int, int]], list[str], str | None]:
    """name -> (data offset, size), names in order, and the error that stopped reading (if any)."""
    members: dict[str, tuple[int, int]] = {}
    order: list[str] = []
    try:
        for m in tar_members(io.BytesIO(data)):
            if m.is_file:
                members[m.name] = (m.offset, m.size)
                order.append(m.name)
                if m.offset + m.size > len(data):
                    return members, order, f"member {m.name} runs past the end of the file"
    except TarError as e:
        return members, order, str(e) or type(e).__name__
    return members, order, None


def _jpeg_problem(jpg: bytes, deep: bool, shape: tuple[int, int] | None) -> str | None:
    if not jpg.startswith(SOI):
        return "not a JPEG (no SOI marker)"
    if not jpg.endswith(EOI):
        return "JPEG truncated (no EOI marker)"
    if deep:
        import cv2
        import numpy as np
        img = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            return "JPEG does not decode"
        if shape is not None and img.shape[:2] != shape:
            return f"JPEG is {img.shape[1]}x{img.shape[0]}, manifest says {shape[1]}x{shape[0]}"
    return None


def _check_shard(report: Report, root: str, rel: str, record: dict | None, deep: bool):
    """Read one shard; check size/sha256 against its record. Returns (bytes, members) or None."""
    path = storage.join(root, rel)
    try:
        data = storage.read_bytes(path)
    except DatagenError as e:
        report.bad(rel, f"cannot read: {e}")
        return None
    report.shards += 1
    if record:
        if record.get("size") is not None and len(data) != record["size"]:
            how = "truncated" if len(data) < record["size"] else "longer than recorded"
            report.bad(rel, f"{how}: {len(data)} bytes, dataset.json records {record['size']}")
        elif record.get("sha256") and hashlib.sha256(data).hexdigest() != record["sha256"]:
            report.bad(rel, "corrupt: sha256 differs from the one recorded at write time")
    members, order, err = _members(data)
    if err:
        report.bad(rel, f"unreadable tar (truncated or corrupt): {err}")
    return data, members, order


def _folder_listing(report: Report, root: str, sub: str) -> set[str]:
    names = storage.listdir(storage.join(root, sub), temporary=True)
    for n in names:
        if storage.is_temporary(n):
            report.warnings.append(f"{sub}/{n}: temporary file of an interrupted write (never merged)")
    return {f"{sub}/{n}" for n in names if n.endswith(".tar") and not storage.is_temporary(n)}


def _records(doc: dict, section: str) -> dict[str, dict]:
    sec = doc.get(section)
    if not isinstance(sec, dict):
        return {}
    return {s["path"]: s for s in sec.get("shards", []) if isinstance(s, dict) and s.get("path")}


def _check_jpeg(report: Report, rel: str, name: str, jpg: bytes, deep: bool, hw) -> None:
    report.images += 1
    why = _jpeg_problem(jpg, deep, hw)
    if deep and why is None:
        report.decoded += 1
    if why:
        report.bad(rel, f"{name}: {why}")


def _check_json(report: Report, rel: str, name: str, blob: bytes, field: str, want: str) -> dict | None:
    """A sample's JSON member must parse and name its own sample; the object, or None."""
    try:
        meta = json.loads(blob)
    except (ValueError, RecursionError):
        report.bad(rel, f"{name} is not valid JSON")
        return None
    got = meta.get(field) if isinstance(meta, dict) else None
    if got != want:
        report.bad(rel, f"{name} names {field.split('_')[0]} {got!r}")
    return meta if isinstance(meta, dict) else None


def _extra_members(report: Report, rel: str, order, listed: set, manifest_name: str) -> None:
    for name in order:
        if name not in listed:
            report.bad(rel, f"{name}: in the shard but not in {manifest_name}")


# --- views ---

def _shards(report: Report, root: str, folder: str, t: dict, records: dict, deep: bool):
    """(shard, its manifest rows, its checked contents) for every shard a manifest or record names.

    Extra, missing and unrecorded shards and count mismatches are reported here, once for both
    views/ and pairs/.
    """
    rows_by_shard: dict[str, list[int]] = {}
    for k, s in enumerate(t["shard"]):
        rows_by_shard.setdefault(s, []).append(k)
    on_disk = _folder_listing(report, root, folder)
    expected = set(rows_by_shard) | set(records)
    for rel in sorted(on_disk - expected):
        report.bad(rel, "extra shard: in no manifest")
    for rel in sorted(expected):
        rows = rows_by_shard.get(rel, [])
        rec = records.get(rel)
        if storage.relpath_problem(rel):
            report.bad(str(rel), "not a path inside the dataset folder (not read)")
            continue
        if rel not in on_disk:
            report.bad(rel, f"missing shard ({len(rows)} manifest row(s) without their sample)")
            continue
        if records and rec is None:
            report.bad(rel, "not recorded in dataset.json (no checksum)")
        if rec is not None and rec.get("count") is not None and rec["count"] != len(rows):
            report.bad(rel, f"dataset.json records {rec['count']} samples, {folder}.parquet has {len(rows)} rows")
        got = _check_shard(report, root, rel, rec, deep)
        if got is not None:
            yield rel, rows, got


def _verify_views(report: Report, root: str, doc: dict, deep: bool) -> dict:
    """The views table (checked against its shards), {} when there is none."""
    path = storage.join(root, VIEWS_PARQUET)
    records = _records(doc, "render")
    if not storage.exists(path):
        if records:
            report.bad(VIEWS_PARQUET, "missing (dataset.json records view shards)")
        return {}
    t = _table(path, "views").to_pydict()
    ids = t["view_id"]
    crcs = t.get("crc32") or [None] * len(ids)
    for rel, rows, (data, members, order) in _shards(report, root, "views", t, records, deep):
        listed = set()
        for k in rows:
            vid = ids[k]
            name = f"{vid}.jpg"
            listed.update((name, f"{vid}.json"))
            if name not in members:
                report.bad(rel, f"manifest row {vid} without its sample ({name} not in the shard)")
                continue
            report.samples += 1
            off, size = members[name]
            if (off, size) != (t["offset"][k], t["size"][k]):
                report.bad(rel, f"{name}: at offset {off} size {size}, manifest says "
                                f"offset {t['offset'][k]} size {t['size'][k]}")
            _check_jpeg(report, rel, name, data[off:off + size], deep, (t["height"][k], t["width"][k]))
            why = crc_problem(data[off:off + size], crcs[k])
            if why:
                report.bad(rel, f"{name}: {why}")
            meta = members.get(f"{vid}.json")
            if meta is None:
                report.bad(rel, f"{vid}.json missing")
            else:
                _check_json(report, rel, f"{vid}.json", data[meta[0]:meta[0] + meta[1]], "view_id", vid)
        _extra_members(report, rel, order, listed, VIEWS_PARQUET)
    return t


# --- pairs ---

def _verify_index(report: Report, root: str, doc: dict, t: dict, views: dict) -> None:
    """An index dataset: no pair shard, and every pair points at its views' bytes exactly where
    views.parquet (checked against the view shards) has them, in view shards unchanged since pairing."""
    for rel in sorted(_folder_listing(report, root, "pairs")):
        report.bad(rel, "a pair shard in an index dataset (pairs.parquet points into the view shards)")
    render = _records(doc, "render")
    for rec in (doc.get("pair") or {}).get("view_shards", []):
        now = render.get(rec.get("path"))
        if now is None or (now.get("size"), now.get("sha256")) != (rec.get("size"), rec.get("sha256")):
            report.bad(rec.get("path", "?"), "view shard changed since pairing (dataset.json's render and "
                                             "pair sections disagree): the pairs' offsets may point at other bytes")
    where = {v: (sh, off, n, c) for v, sh, off, n, c in zip(views.get("view_id", []), views.get("shard", []),
                                                             views.get("offset", []), views.get("size", []),
                                                             views.get("crc32", []))}
    bad = 0
    for j in "12":
        cols = (t["pair_id"], t[f"view{j}"], t[f"view{j}_shard"], t[f"view{j}_offset"], t[f"view{j}_size"],
                t.get(f"view{j}_crc32") or [None] * len(t["pair_id"]))
        for pid, vid, *ref in zip(*cols):
            w = where.get(vid)
            if w is not None and w != tuple(ref):
                bad += 1
                if bad <= 5:
                    report.bad(PAIRS_PARQUET, f"{pid}: view{j} {vid} at {ref[0]} offset {ref[1]} size {ref[2]} "
                                              f"crc32 {ref[3]}, views.parquet says {w[0]} offset {w[1]} size {w[2]} "
                                              f"crc32 {w[3]}")
    if bad > 5:
        report.bad(PAIRS_PARQUET, f"{bad} view references in all disagree with views.parquet")
    report.samples += len(t["pair_id"])


MIX_SLACK = 5  # pairs: rounding of the mix's quotas and of --test-pairs' scaling, at most 4 a class


def _verify_mix(report: Report, doc: dict, t: dict) -> None:
    """Under --overlap-mix every split and kind holds the mix's shares (datagen.pairs.cuts)."""
    weights = (doc.get("pair") or {}).get("mix_weights")
    if not isinstance(weights, dict):
        return
    split, overlap = np.asarray(t["split"]), np.asarray(t["overlap"])
    same = np.asarray(t["pano1"]) == np.asarray(t["pano2"])
    for s in np.unique(split).tolist():
        for kind, m in (("same-panorama", same), ("cross-panorama", ~same)):
            m = m & (split == s)
            n = int(m.sum())
            got = {c: int(np.sum(m & (overlap == c))) for c in weights}
            if any(abs(got[c] - float(w) * n) >= MIX_SLACK for c, w in weights.items()):
                want = "/".join(f"{float(w) * n:.0f}" for w in weights.values())
                report.bad(PAIRS_PARQUET, f"{s} {kind} pairs: {'/'.join(map(str, got.values()))} "
                                          f"{'/'.join(weights)}, the recorded overlap mix asks {want}")


def _verify_order(report: Report, t: dict) -> None:
    """Each split's order must be a random permutation: a streaming loader shuffles only locally."""
    for split, o in order_report(t).items():
        w = o.worst()
        if o.p < ORDER_ALPHA and w is not None:
            report.bad(PAIRS_PARQUET, f"{split}: the order of the pairs depends on their labels ({w.label} "
                                      f"across {w.blocks}: chi2 {w.chi2:.1f}, df {w.df}, p = {o.p:.2g}): shards "
                                      "and batches are not random draws of the split; pair it again with this datagen")


def _verify_pairs(report: Report, root: str, doc: dict, deep: bool, views: dict) -> None:
    path = storage.join(root, PAIRS_PARQUET)
    records = _records(doc, "pair")
    if not storage.exists(path):
        if records:
            report.bad(PAIRS_PARQUET, "missing (dataset.json records pair shards)")
        return
    table, problems, warnings = verify_parts(root, doc)
    for where, what in problems:
        report.bad(where, what)
    report.warnings += warnings
    if table is None:
        return
    t = table.to_pydict()
    if views:
        unknown = sorted({v for c in ("view1", "view2") for v in t[c]} - set(views["view_id"]))
        if unknown:
            report.bad(PAIRS_PARQUET, f"{len(unknown)} pair view(s) not in views.parquet, e.g. {unknown[0]}")
    _verify_order(report, t)
    _verify_mix(report, doc, t)
    if "view1_offset" in t:
        _verify_index(report, root, doc, t, views)
        return
    for rel, rows, (data, members, order) in _shards(report, root, "pairs", t, records, deep):
        rows = sorted(rows, key=lambda k: t["index"][k])
        keys = list(dict.fromkeys(n.partition(".")[0] for n in order))
        listed = set()
        for k in rows:
            pid, idx = t["pair_id"][k], t["index"][k]
            names = [f"{pid}.{ext}" for ext in PAIR_MEMBERS]
            listed.update(names)
            if not any(n in members for n in names):
                report.bad(rel, f"manifest row {pid} without its sample")
                continue
            report.samples += 1
            if idx >= len(keys) or keys[idx] != pid:
                report.bad(rel, f"{pid}: not at index {idx} of the shard")
            blobs = {}
            for n in names:
                if n not in members:
                    report.bad(rel, f"{n} missing")
                    continue
                off, size = members[n]
                blobs[n] = blob = data[off:off + size]
                if n.endswith(".jpg"):
                    _check_jpeg(report, rel, n, blob, deep, None)
            meta = _check_json(report, rel, f"{pid}.json", blobs[f"{pid}.json"], "pair_id", pid) \
                if f"{pid}.json" in blobs else None
            for ext, crc in zip(("img1.jpg", "img2.jpg"), CRC_COLUMNS):
                if meta is not None and f"{pid}.{ext}" in blobs:
                    why = crc_problem(blobs[f"{pid}.{ext}"], meta.get(crc))
                    if why:
                        report.bad(rel, f"{pid}.{ext}: {why}")
        _extra_members(report, rel, order, listed, PAIRS_PARQUET)


def verify_dataset(data_dir: str | os.PathLike, deep: bool = False) -> Report:
    """Check every shard of DIR against its manifests; the Report lists what is wrong."""
    root = os.fspath(data_dir)
    if not storage.is_url(root):
        root = str(storage.local_path(root))  # file:// too
        if not os.path.isdir(root):
            raise DatagenError(f"{root}: not a folder")
    report = Report(root)
    doc: dict = {}
    ds = storage.join(root, DATASET_JSON)
    if storage.exists(ds):
        try:
            doc = json.loads(storage.read_bytes(ds))
        except (ValueError, UnicodeDecodeError, RecursionError) as e:
            report.bad(DATASET_JSON, f"not valid JSON: {e}")
        if doc and doc.get("format_version") != FORMAT_VERSION:
            raise DatagenError(f"{ds}: written by format version {doc.get('format_version')}, "
                               f"this datagen reads version {FORMAT_VERSION}")
    elif storage.exists(storage.join(root, VIEWS_PARQUET)):
        report.bad(DATASET_JSON, "missing: no shard checksums to verify against")
    has_views = storage.exists(storage.join(root, VIEWS_PARQUET)) or "render" in doc
    has_pairs = storage.exists(storage.join(root, PAIRS_PARQUET)) or "pair" in doc
    if not (has_views or has_pairs):
        raise DatagenError(f"{root}: no datagen dataset here (no views.parquet, pairs.parquet or dataset.json)")
    for stage, present in (("render", has_views), ("pair", has_pairs)):
        why = manifest.unfinished_stage(doc, stage) if present and doc else None
        if why:  # its outputs may be a mix of runs, or stop short: nothing here can vouch for them
            report.bad(DATASET_JSON, why)
    views = _verify_views(report, root, doc, deep)
    _verify_pairs(report, root, doc, deep, views)
    return report
