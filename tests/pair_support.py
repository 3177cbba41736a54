"""Shared helpers and fixtures of the pair tests: small data folders as `datagen render` leaves them.

    make_views_dir / street   views.parquet, view shards (real or small JPEGs) and dataset.json from a catalog
    street_views / write_views_dir   a views table of panoramas along random-walk streets, written straight
                              to views.parquet with stand-in view shards (no images: for the index store)
    street_dir, streets_dir   module-scoped fixtures of each (tests/conftest.py imports them)
    load_pairs, parquet_bytes pairs.parquet read by pyarrow.dataset (the folder as one table), and its bytes

Test modules import the helpers from here, never from one another.
"""
from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import shutil
import zlib
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy.spatial.transform import Rotation

from conftest import SAMPLE_PANORAMAS as PANOS
from datagen.shards import manifest
from datagen.shards.layout import VIEW_SCHEMA
from datagen.shards.tar import write_shard
from datagen.sources.catalog import load_catalog


# --- a small DIR as `datagen render` writes it (views.parquet, view shards, dataset.json) ---

def write_catalog(path: Path, rows: list[dict]) -> Path:
    cols = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, cols)
        w.writeheader()
        w.writerows(rows)
    return path


def make_views_dir(out: Path, catalog_rows: list[dict], *, views_per_pano=12, seed=0, size=32,
                   render=False, pitch_max=30.0, yaw_max=180.0, per_shard=25, shuffle_rows=False) -> Path:
    """Views with random yaw/pitch; JPEGs are real crops when `render`, else small unique images."""
    out.mkdir(parents=True, exist_ok=True)
    cat_path = write_catalog(out / "catalog.csv", catalog_rows)
    cat = load_catalog(cat_path)
    rng = np.random.default_rng(seed)
    rows, samples = [], []
    for p in cat.panoramas:
        sampler = None
        if render:
            from datagen.views.perspective import PanoramaSampler
            sampler = PanoramaSampler(cv2.imread(p.path), size, size, 90.0)
        for k in range(views_per_pano):
            yaw, pitch = rng.uniform(-yaw_max, yaw_max), rng.uniform(-pitch_max, pitch_max)
            if sampler is not None:
                img = sampler.render(yaw, pitch, heading_deg=p.heading_deg)
            else:
                img = rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)
            jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
            vid = f"{p.key}-{k:03d}"
            wy = float((p.heading_deg + yaw + 180) % 360 - 180)
            R = Rotation.from_euler("YX", [wy, pitch], degrees=True).as_matrix().T
            rows.append(dict(view_id=vid, pano_id=p.pano_id, scene_id=p.scene_id, yaw_deg=yaw, pitch_deg=pitch,
                             roll_deg=0.0, fov_deg=90.0, width=size, height=size, heading_deg=p.heading_deg,
                             pano_pitch_deg=0.0, pano_roll_deg=0.0, world_yaw_deg=wy, east_m=p.east_m,
                             north_m=p.north_m, up_m=p.up_m, rotation=R.reshape(-1).tolist(), crc32=zlib.crc32(jpg)))
            samples.append((vid, {"jpg": jpg, "json": json.dumps({"view_id": vid}).encode()}))
    shards = []
    for s in range(0, len(samples), per_shard):
        rel = f"views/views-{s // per_shard:06d}.tar"
        info = write_shard(out / rel, samples[s:s + per_shard])
        for r in rows[s:s + per_shard]:
            m = info.members[r["view_id"]]["jpg"]
            r.update(shard=rel, offset=m.offset, size=m.size)
        data = (out / rel).read_bytes()  # recorded as render does: the bytes on disk
        shards.append({"path": rel, "count": info.count, "size": len(data),
                       "sha256": hashlib.sha256(data).hexdigest()})
    if shuffle_rows:
        rows = [rows[i] for i in rng.permutation(len(rows))]
    manifest.write_table(out / "views.parquet", pa.Table.from_pylist(rows), kind="views")
    manifest.update_dataset(out, "render", {"catalog": cat.describe(), "seed": seed, "shards": shards})
    return out


def street(n=12, spacing=4.0, scenes=3, heading=37.0, latlon=False):
    """Panoramas along a line; every third has another heading; sample images cycle."""
    imgs = sorted(PANOS.glob("*.jpg"))
    rows = []
    for i in range(n):
        r = {"pano_id": f"p{i:02d}", "path": str(imgs[i % len(imgs)]), "scene_id": f"s{i * scenes // n}",
             "heading_deg": heading * (i % 3)}
        e, nn, u = spacing * i * 0.8, spacing * i * 0.6, 0.1 * i
        if latlon:
            lat0, lon0 = 47.0, 8.0
            r.update(lat=lat0 + nn / 6371000.0 * 180 / math.pi,
                     lon=lon0 + e / (6371000.0 * math.cos(math.radians(lat0))) * 180 / math.pi, alt_m=400 + u)
        else:
            r.update(x_m=e, y_m=nn, z_m=u)
        rows.append(r)
    return rows


@pytest.fixture(scope="module")
def street_dir(tmp_path_factory):
    return make_views_dir(tmp_path_factory.mktemp("street"), street(), views_per_pano=12)


# --- views tables without images, for the index store ---

def street_views(n_panos: int, views: int, *, n_streets: int = 4, seed: int = 0) -> dict:
    """Panoramas 3-5 m apart along slowly turning random walks that cross; a scene per street."""
    rng = np.random.default_rng(seed)
    per = -(-n_panos // n_streets)
    side = per * 2.0
    start = rng.uniform(0, side, (n_streets, 2))
    head = rng.uniform(0, 2 * np.pi, (n_streets, 1)) + np.cumsum(rng.normal(0, 0.1, (n_streets, per)), 1)
    step = rng.uniform(3.0, 5.0, (n_streets, per))
    xy = (start[:, None] + np.cumsum(np.stack([np.cos(head), np.sin(head)], -1) * step[..., None], 1))
    xy = xy.reshape(-1, 2)[:n_panos]
    scene = np.repeat(np.arange(n_streets), per)[:n_panos]
    n = n_panos * views
    heading = np.repeat(rng.uniform(-180, 180, n_panos), views)
    yaw = rng.uniform(-180, 180, n)
    return {"view_id": np.array([f"p{i:05d}-{k:02d}" for i in range(n_panos) for k in range(views)]),
            "pano_id": np.repeat([f"p{i:05d}" for i in range(n_panos)], views),
            "scene_id": np.repeat([f"s{s}" for s in scene], views),
            "yaw_deg": yaw, "pitch_deg": rng.uniform(-40, 40, n), "roll_deg": np.zeros(n),
            "fov_deg": np.full(n, 90.0), "width": np.full(n, 64, np.int32), "height": np.full(n, 64, np.int32),
            "shard": np.array([f"views/views-{i // 500:06d}.tar" for i in range(n)]),
            "offset": np.arange(n, dtype=np.int64) % 500 * 1024, "size": np.full(n, 1000, np.int64),
            "heading_deg": heading, "pano_pitch_deg": np.zeros(n), "pano_roll_deg": np.zeros(n),
            "world_yaw_deg": (heading + yaw + 180) % 360 - 180,
            "east_m": np.repeat(xy[:, 0], views), "north_m": np.repeat(xy[:, 1], views),
            "up_m": np.repeat(rng.normal(0, 0.2, n_panos), views), "crc32": np.zeros(n, np.int64)}


def write_views_dir(d: Path, views: dict, row_group: int | None = None) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    n = len(views["view_id"])
    cols = {f.name: pa.array(views[f.name], f.type) if f.name in views else pa.nulls(n, f.type)
            for f in VIEW_SCHEMA}
    table = pa.table(cols, schema=VIEW_SCHEMA)
    manifest.write_table(d / "views.parquet", table, kind="views")
    if row_group:  # several row groups: several scan/partition units
        meta = pq.read_schema(d / "views.parquet").metadata
        pq.write_table(table.replace_schema_metadata(meta), d / "views.parquet", row_group_size=row_group)
    # stand-in view shards (sparse, of the size the offsets need) and their records: the index store checks sizes
    ends: dict = {}
    for sh, off, size in zip(views["shard"].tolist(), views["offset"].tolist(), views["size"].tolist()):
        ends[sh] = max(ends.get(sh, 0), off + size)
    records = []
    for sh, end in sorted(ends.items()):
        (d / sh).parent.mkdir(parents=True, exist_ok=True)
        os.truncate(_touch(d / sh), end)
        records.append({"path": sh, "size": end, "sha256": hashlib.sha256(b"\0" * end).hexdigest()})
    manifest.update_dataset(d, "render", {"status": "complete", "shards": records})
    return d


def _touch(p: Path) -> Path:
    p.touch()
    return p


# pair_dataset options of the street_views tests, and units small enough that there are many
KW = dict(max_translation=10.0, min_translation=2.0, pairs_per_pano=8, cross_pairs_per_pano=24, test_pairs=150,
          shard_size=100, store="index", progress=False, seed=3)
SMALL = dict(unit_views=300, bucket_pairs=2000)  # on streets_dir: 8 pairing units, 32 shuffles (was 10 and 64: 2x slower)


@pytest.fixture(scope="module")
def streets_dir(tmp_path_factory):
    return write_views_dir(tmp_path_factory.mktemp("streets"), street_views(400, 6), row_group=1000)


def copy_dir(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def views_table(d: Path) -> pa.Table:
    """DIR/views.parquet as an Arrow table."""
    return pq.read_table(d / "views.parquet")


# --- reading what `pair` wrote ---

def load_pairs(d: Path) -> list[dict]:
    """DIR/pairs.parquet's rows, read by pyarrow.dataset: the folder of parts as one table."""
    return pq.read_table(d / "pairs.parquet").to_pylist()


def parquet_bytes(d: Path) -> dict[str, bytes]:
    """Every file of DIR/pairs.parquet/ by name: the bytes to compare between two runs."""
    return {p.name: p.read_bytes() for p in sorted((d / "pairs.parquet").iterdir())}


def rewrite_pairs(d: Path, table: pa.Table) -> None:
    """Write `table` over DIR/pairs.parquet's parts (the same rows per part, the same schema and stamp)
    and record the parts' new sizes and sha256s in dataset.json, as a tool that edits it would. The
    folder's sha256 is that of `sha256sum`'s lines for the parts (manifests/pairs.md)."""
    doc = json.loads((d / "dataset.json").read_text())
    rec, row = doc["pair"]["pairs_parquet"], 0
    for part in rec["parts"]:
        path = d / part["path"]
        schema = pq.read_schema(path)
        pq.write_table(table.slice(row, part["rows"]).cast(schema), path)
        row += part["rows"]
        data = path.read_bytes()
        part.update(size=len(data), sha256=hashlib.sha256(data).hexdigest())
    lines = "".join(f"{p['sha256']}  {Path(p['path']).name}\n" for p in rec["parts"])
    rec["sha256"] = hashlib.sha256(lines.encode()).hexdigest()
    (d / "dataset.json").write_text(json.dumps(doc))
