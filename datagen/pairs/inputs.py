"""What the pair stage checks of its inputs before it writes: views.parquet's columns and
positions, and the view shards the pairs point at or copy from."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np

from datagen import DatagenError, storage
from datagen.pairs import units as U
from datagen.shards import manifest
from datagen.shards.layout import VIEW_COLUMNS, VIEWS_KIND
from datagen.shards.tar import sha256_file


def check_view_shards(data_dir, shards: list[str], render: dict, workers: int = 1, digest: bool = True) -> None:
    """Each view shard still has the size and sha256 `datagen render` recorded, or a DatagenError.
    Without `digest` (the index store, which reads no image byte) the size only.

    Done once per run in the driver: every pair shard copies from nearly every view shard (the
    pairs are globally shuffled), so hashing in the workers would hash each view shard once per
    pair shard. Hashing runs on threads (hashlib and file reads release the GIL).
    """
    recorded = {s.get("path"): s for s in render.get("shards", []) if isinstance(s, dict)}
    for rel in shards:
        storage.check_relpath(rel, "view shard", storage.join(data_dir, "views.parquet"))
        path = storage.join(data_dir, rel)
        rec = recorded.get(rel)
        if rec is None or rec.get("size") is None or not rec.get("sha256"):
            raise DatagenError(f"{path}: no size/sha256 recorded for it in dataset.json's render section; "
                               "rerun datagen render")
        if not storage.exists(path):
            raise DatagenError(f"{path}: missing since render; rerun datagen render")
        got = storage.size(path)
        if got != rec["size"]:
            raise DatagenError(f"{path}: changed since render: {got} bytes, dataset.json records "
                               f"{rec['size']}; rerun datagen render")
    if not digest:
        return
    with ThreadPoolExecutor(max(1, min(workers, len(shards)))) as pool:
        digests = list(pool.map(lambda rel: sha256_file(storage.join(data_dir, rel)), shards))
    for rel, digest in zip(shards, digests):  # the first bad one in shard order: the same line every run
        if digest != recorded[rel]["sha256"]:
            raise DatagenError(f"{storage.join(data_dir, rel)}: changed since render: sha256 differs; "
                               "rerun datagen render")


def plan_views(views_path):
    pf = U.views_file(views_path)
    manifest.check_table_version(views_path, pf.schema_arrow.empty_table(), kind=VIEWS_KIND)
    missing = [c for c in VIEW_COLUMNS if c not in pf.schema_arrow.names]
    if missing:
        raise DatagenError(f"{views_path}: missing column(s) {', '.join(missing)}")
    sizes = [pf.metadata.row_group(i).num_rows for i in range(pf.num_row_groups)]
    return sizes, np.r_[0, np.cumsum(sizes)[:-1]].astype(np.int64)


def check_scan(scans, views_path) -> None:
    bad = sum(s["bad_views"] for s in scans)
    if bad and bad == sum(s["views"] for s in scans):
        raise DatagenError(f"{views_path}: no panorama has a position (east_m/north_m/up_m are NaN); "
                           "--max-translation needs positions in the catalog")
    if bad:
        first = next(s["bad_first"] for s in scans if s["bad_first"] is not None)
        raise DatagenError(f"{views_path}: panorama {first!r} has no position (NaN), "
                           f"{sum(s['bad_panos'] for s in scans)} panorama(s) in all; "
                           "--max-translation needs a position for every panorama")
