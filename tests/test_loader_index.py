"""PairLoader over an index-store folder (`datagen pair --store index`: no pair tar, JPEGs read by
offset from the view shards) against the same render paired with copied shards.

Oracles: the copied-shards loader (its tar path shares no code with the by-reference read) for
whole batches; views.parquet read with plain file reads, and pairs.parquet read with pyarrow,
for each sample's bytes and JSON.
"""
from __future__ import annotations

import collections
import json
import os
import re
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from datagen import DatagenError, storage
from datagen.loader import PairLoader
from datagen.pairs.stage import pair_dataset
from datagen.shards.index import ViewReader, jpeg_problem, pair_samples
from datagen.shards.pairs import INDEX_COLUMNS, TABLE_COLUMNS
from datagen.shards.tar import read_shard
from datagen.views.render import render_dataset

from conftest import sample_dir

PAIR = dict(shard_size=16, test_pairs=10, seed=7, workers=1, progress=False)
BATCH_KEYS = ("img1", "img2", "rel_yaw_bin", "pitch1_bin", "pitch2_bin", "rotation", "overlap")
pytestmark = pytest.mark.filterwarnings("ignore:This DataLoader will create")


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> dict[str, Path]:
    """One render (3 panoramas, 12 views of 64 px each, a view shard per panorama) paired twice with
    the same seed: {"shards": copied pair shards, "index": the index store}."""
    root = tmp_path_factory.mktemp("index")
    panos = root / "panos"
    panos.mkdir()
    for name in ("interior", "city", "courtyard"):
        img = cv2.imread(str(sample_dir() / f"{name}.jpg"))
        cv2.imwrite(str(panos / f"{name}.jpg"), cv2.resize(img, (256, 128), interpolation=cv2.INTER_AREA))
    render_dataset(panos, root / "render", views_per_pano=12, size=64, panos_per_shard=1, workers=1, progress=False)
    out = {}
    for store in ("shards", "index"):
        shutil.copytree(root / "render", root / store)
        pair_dataset(root / store, store=store, **PAIR)
        out[store] = root / store
    assert not (out["index"] / "pairs").exists() and len(list((out["shards"] / "pairs").glob("*.tar"))) > 5
    return out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _rows(d: Path) -> list[dict]:
    return pq.read_table(d / "pairs.parquet").to_pylist()


def _parts(d: Path) -> list[Path]:
    return sorted((d / "pairs.parquet").glob("part-*.parquet"))


def _rewrite(d: Path, rows: list[dict], counts: list[int] | None = None) -> None:
    """pairs.parquet's parts with these rows (`counts` a part, default each part's recorded count, the
    last one the rest), one row group a part, same schema and metadata (the version stamp);
    dataset.json not updated."""
    import pyarrow as pa
    parts = _parts(d)
    doc = json.loads((d / "dataset.json").read_text())
    counts = counts or [p["rows"] for p in doc["pair"]["pairs_parquet"]["parts"]]
    row = 0
    for k, path in enumerate(parts):
        n = len(rows) - row if k == len(parts) - 1 else counts[k]
        schema = pq.read_schema(path)
        pq.write_table(pa.Table.from_pylist(rows[row:row + n], schema=schema), path)
        row += n


def _batches(loader) -> list[dict]:
    return [{k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in b.items()} for b in loader]


def _same(a: list[dict], b: list[dict]) -> None:
    assert [x["pair_id"] for x in a] == [y["pair_id"] for y in b]
    for x, y in zip(a, b):
        for k in BATCH_KEYS:
            assert torch.equal(x[k], y[k]), (k, x["pair_id"])


def _ids(batches) -> list[str]:
    return [p for b in batches for p in b["pair_id"]]


def test_samples_are_the_copied_shards_bytes(stores):
    """Every sample built by reference equals the pair shard's (JSON bytes included); its JPEGs are
    the views' own bytes found through views.parquet, its JSON the pairs.parquet row."""
    views = {r["view_id"]: r for r in pq.read_table(stores["index"] / "views.parquet").to_pylist()}
    rows = _rows(stores["index"])
    table = pq.read_table(stores["index"] / "pairs.parquet")
    copied = {k: p for sh in sorted(set(r["shard"] for r in rows))
              for k, p in read_shard(stores["shards"] / sh)}
    assert len(copied) == len(rows) > 100
    with ViewReader(stores["index"], max_open=1) as reader:
        got = pair_samples({c: table.column(c) for c in table.column_names}, reader, TABLE_COLUMNS)
        assert len(reader.ranges.open_files()) <= 1  # 3 view shards through one descriptor
    json_order = [c for c in table.column_names if c not in INDEX_COLUMNS]
    for row, s in zip(rows, got):
        assert s.bad is None and s.lost is None and s.key == row["pair_id"]
        assert s.parts == copied[s.key]
        meta = json.loads(s.parts["json"])
        assert list(meta) == json_order and meta == {c: row[c] for c in json_order}
        for j in "12":
            v = views[row[f"view{j}"]]
            with open(stores["index"] / v["shard"], "rb") as f:
                f.seek(v["offset"])
                assert s.parts[f"img{j}.jpg"] == f.read(v["size"])
    assert jpeg_problem(b"\xff\xd8\xff\xe0xx\xff\xd9") is None
    assert "starts" in jpeg_problem(b"\xfe\xd8\xff\xe0xx\xff\xd9") and "ends" in jpeg_problem(b"\xff\xd8\xff\xe0x\xd9")


@pytest.mark.parametrize("workers,ragged", [(0, "drop"), (2, "pad")])
def test_same_batches_as_copied_shards(stores, workers, ragged):
    """Two ranks, two epochs: byte-identical batches, each pair once per epoch, a new order each epoch."""
    kw = dict(batch_size=5, image_size=32, shuffle_buffer=20, seed=11, num_workers=workers, world_size=2,
              ragged=ragged)
    train = {r["pair_id"] for r in _rows(stores["index"]) if r["split"] == "train"}
    loaders = {s: [PairLoader(stores[s], rank=r, **kw) for r in (0, 1)] for s in stores}
    assert [len(ld) for ld in loaders["index"]] == [len(ld) for ld in loaders["shards"]]
    orders = []
    for epoch in range(2):
        seen = []
        for r in (0, 1):
            got = {s: _batches(loaders[s][r]) for s in stores}
            _same(got["index"], got["shards"])
            assert len(got["index"]) == len(loaders["index"][r])
            seen += _ids(got["index"])
        count = collections.Counter(seen)
        if ragged == "drop":
            assert max(count.values()) == 1 and len(train - set(count)) == loaders["index"][0].dropped_per_epoch
        else:
            assert set(count) == train
        orders.append(seen)
    assert orders[0] != orders[1] and set(orders[0]) == set(orders[1])
    for r in (0, 1):
        assert loaders["index"][r].stats == loaders["shards"][r].stats
        assert loaders["index"][r].stats["bad_samples"] == loaders["index"][r].stats["skipped_samples"] == 0


def test_test_split_and_file_url(stores):
    kw = dict(split="test", batch_size=3, image_size=32, num_workers=0, world_size=1, ragged="pad", shuffle=False)
    _same(_batches(PairLoader(f"file://{stores['index']}", **kw)), _batches(PairLoader(stores["shards"], **kw)))


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_mid_epoch(stores, workers):
    kw = dict(batch_size=4, image_size=32, shuffle_buffer=16, seed=2, num_workers=workers, rank=1, world_size=2,
              ragged="pad")
    ref = PairLoader(stores["shards"], **kw)
    ref.set_epoch(1)
    ref = _batches(ref)
    first = PairLoader(stores["index"], **kw)
    first.set_epoch(1)
    it = iter(first)
    head = [{k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in next(it).items()} for _ in range(3)]
    state = first.state_dict()
    it.close()
    resumed = PairLoader(stores["index"], **kw)
    resumed.load_state_dict(state)
    resumed.set_epoch(1)
    _same(head + _batches(resumed), ref)


def _view_of(d: Path, split: str = "train") -> tuple[dict, list[str]]:
    """A view used by some pairs of `split`, and those pairs' ids."""
    rows = [r for r in _rows(d) if r["split"] == split]
    use = collections.Counter(v for r in rows for v in (r["view1"], r["view2"]))
    vid = sorted(use, key=lambda v: (-use[v], v))[0]
    view = next(r for r in pq.read_table(d / "views.parquet").to_pylist() if r["view_id"] == vid)
    return view, sorted(r["pair_id"] for r in rows if vid in (r["view1"], r["view2"]))


def _one_pass(d: Path, **kw) -> tuple[PairLoader, list[str], list[str]]:
    """One unshuffled epoch in batches of 1 (every pair read once): loader, pair ids, warnings."""
    ld = PairLoader(d, **{**dict(batch_size=1, image_size=32, shuffle=False, num_workers=0, world_size=1), **kw})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = _ids(ld)
    return ld, got, [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]


CRC = r"img[12].jpg: crc32 [0-9a-f]{8}, its manifest records [0-9a-f]{8}: other bytes"


@pytest.mark.parametrize("pos,problem", [(0, "img[12].jpg: not a JPEG"), (4, CRC), ("middle", CRC)])
def test_flipped_byte_is_a_counted_bad_sample(stores, tmp_path, pos, problem):
    """A byte of a view's JPEG flipped in place (same size: the construction check passes): every
    pair using that view is skipped, counted and named; the others come through. A byte in the
    middle of the image still decodes (to other pixels): only the crc32 sees it."""
    d = _copy(stores["index"], tmp_path / "d")
    view, hit = _view_of(d)
    path = d / view["shard"]
    data = bytearray(path.read_bytes())
    data[view["offset"] + (view["size"] // 2 if pos == "middle" else pos)] ^= 0xFF
    path.write_bytes(bytes(data))
    ld, got, msgs = _one_pass(d)
    train = {r["pair_id"] for r in _rows(d) if r["split"] == "train"}
    assert ld.stats["bad_samples"] == ld.stats["skipped_samples"] == len(hit) > 0
    assert len(got) == len(train) and set(got) == train - set(hit)  # bad ones replaced by repeats
    where = f"{view['shard']}@{view['offset']}+{view['size']}"
    for pid in hit:
        assert any(f"sample {pid}: " in m and where in m and re.search(problem, m) for m in msgs), pid


def test_shifted_offset_and_bad_labels_are_counted_bad_samples(stores, tmp_path):
    d = _copy(stores["index"], tmp_path / "d")
    rows = _rows(d)
    train = [i for i, r in enumerate(rows) if r["split"] == "train"]
    shifted, outside, label = rows[train[3]], rows[train[20]], rows[train[40]]
    shifted["view2_offset"] += 1
    outside["view1_offset"] = storage.size(d / outside["view1_shard"]) - 10
    label["rel_yaw_bin"] = 400
    _rewrite(d, rows)
    ld, got, msgs = _one_pass(d)
    assert ld.stats["bad_samples"] == 3 and ld.stats["corrupt_shards"] == 0
    assert not {shifted["pair_id"], outside["pair_id"], label["pair_id"]} & set(got)
    assert any(f"sample {shifted['pair_id']}: img2.jpg: not a JPEG" in m for m in msgs)
    assert any(f"sample {outside['pair_id']}: img1.jpg: bytes" in m and "lie outside the" in m for m in msgs)
    assert any(f"sample {label['pair_id']}: rel_yaw_bin 400" in m for m in msgs)


def test_missing_resized_or_unrecorded_view_shard_refused(stores, tmp_path):
    d = _copy(stores["index"], tmp_path / "d")
    shard = d / "views" / "views-000001.tar"
    size = shard.stat().st_size
    shard.rename(tmp_path / "aside.tar")
    with pytest.raises(DatagenError, match=r"views-000001.tar: named in .*dataset.json \(pair.view_shards\), but not there"):
        PairLoader(d, num_workers=0)
    # without the pair section's list (written by datagen pair), the render's records are checked
    doc = json.loads((d / "dataset.json").read_text())
    del doc["pair"]["view_shards"]
    (d / "dataset.json").write_text(json.dumps(doc))
    with pytest.raises(DatagenError, match=r"views-000001.tar: named in .*dataset.json \(render.shards\), but not there"):
        PairLoader(d, num_workers=0)
    (tmp_path / "aside.tar").rename(shard)
    with open(shard, "ab") as f:
        f.write(b"\0" * 512)
    with pytest.raises(DatagenError, match=rf"views-000001.tar: {size + 512} bytes, .*render.shards\) records {size}"):
        PairLoader(d, num_workers=0)
    # the pair section's own list, when there, is what is checked (here: the grown shard as it is now)
    doc = json.loads((d / "dataset.json").read_text())
    records = [dict(r, size=(d / r["path"]).stat().st_size) for r in doc["render"]["shards"]]
    doc["pair"]["view_shards"] = records
    (d / "dataset.json").write_text(json.dumps(doc))
    PairLoader(d, num_workers=0)
    doc["pair"]["view_shards"] = records[:1] + records[2:]  # a referenced shard not recorded: refused when read
    (d / "dataset.json").write_text(json.dumps(doc))
    with pytest.raises(DatagenError, match="views-000001.tar: a pair refers to it, but dataset.json records no"):
        _one_pass(d)
    doc["pair"]["view_shards"] = []
    (d / "dataset.json").write_text(json.dumps(doc))
    with pytest.raises(DatagenError, match="no view shard records"):
        PairLoader(d, num_workers=0)


@pytest.mark.parametrize("how", ["truncated", "removed"])
def test_view_shard_lost_mid_epoch_is_counted(stores, tmp_path, how):
    """Broken after the loader was built: the samples it cannot give are skipped and counted, the
    view shard counted as corrupt and named, and the epoch keeps its batch count."""
    d = _copy(stores["index"], tmp_path / "d")
    ld = PairLoader(d, batch_size=1, image_size=32, shuffle=False, num_workers=0, world_size=1)
    rel = "views/views-000001.tar"
    cut = (d / rel).stat().st_size // 2
    if how == "truncated":
        os.truncate(d / rel, cut)
    else:
        os.remove(d / rel)
        cut = 0
    lost = [r["pair_id"] for r in _rows(d) if r["split"] == "train" and any(
        r[f"view{j}_shard"] == rel and r[f"view{j}_offset"] + r[f"view{j}_size"] > cut for j in "12")]
    with pytest.warns(RuntimeWarning, match=f"views-000001.tar: unreadable .*{'truncated' if cut else 'No such file'}"):
        got = _ids(ld)
    assert len(got) == len(ld) and lost and not set(lost) & set(got)
    assert ld.stats["skipped_samples"] == ld.stats["padded_samples"] == len(lost)
    assert ld.stats["corrupt_shards"] == 1 and ld.stats["bad_samples"] == 0


def test_changed_pairs_parquet_refused(stores, tmp_path):
    d = _copy(stores["index"], tmp_path / "d")
    rows = _rows(d)
    _rewrite(d, rows[1:] + rows[:1])  # same count, rows moved
    with pytest.raises(DatagenError, match=r"pairs.parquet: row 0 is train pairs/train-000000.tar #1, the shard plan says train pairs/train-000000.tar #0"):
        PairLoader(d, num_workers=0)
    _rewrite(d, rows)
    ld = PairLoader(d, batch_size=4, image_size=32, num_workers=0, world_size=1)
    n_train = sum(r["split"] == "train" for r in rows)
    _rewrite(d, rows[:n_train - 1] + rows[n_train:], [n_train - 1, len(rows) - n_train])  # a train row less
    with pytest.raises(DatagenError, match="pairs.parquet.*: changed since the loader was built"):
        list(ld)
    # rows moved inside the train split: same count, groups
    _rewrite(d, rows[:1] + rows[2:n_train] + rows[1:2] + rows[n_train:])
    with pytest.raises(DatagenError, match=r"pairs.parquet: row \d+ is train pairs/train-0000\d\d.tar #\d+, the shard plan says"):
        list(ld)
    doc = json.loads((d / "dataset.json").read_text())
    doc["pair"]["params"].pop("store")
    (d / "dataset.json").write_text(json.dumps(doc))
    with pytest.raises(DatagenError, match="the pair section records the 'shards' store, but .*pairs.parquet has the index"):
        PairLoader(d, num_workers=0)


@pytest.mark.parametrize("workers", [0, 2])
def test_memory_url(stores, workers):
    """The same folder in fsspec's memory store: listing-based size check, ranged reads (cat_ranges)."""
    import fsspec

    fs = fsspec.filesystem("memory")
    base = f"/idx-{workers}"
    for p in sorted(stores["index"].rglob("*")):
        if p.is_file():
            fs.pipe(f"{base}/{p.relative_to(stores['index'])}", p.read_bytes())
    kw = dict(batch_size=4, image_size=32, seed=4, num_workers=workers, world_size=1)
    _same(_batches(PairLoader(f"memory://{base}", **kw)), _batches(PairLoader(stores["shards"], **kw)))
    fs.pipe(f"{base}/views/views-000002.tar", b"x")
    with pytest.raises(DatagenError, match="views-000002.tar: 1 bytes"):
        PairLoader(f"memory://{base}", **kw)
    fs.rm(base, recursive=True)


def test_s3(stores, bucket):
    """On (moto's) S3 through s3fs, workers forked: ranged GETs in batches (cat_ranges)."""
    base = storage.join(bucket, "idx")
    for p in sorted(stores["index"].rglob("*")):
        if p.is_file():
            storage.write_bytes(storage.join(base, str(p.relative_to(stores["index"]))), p.read_bytes())
    kw = dict(batch_size=4, image_size=32, seed=9, num_workers=2, world_size=1, ragged="pad")
    _same(_batches(PairLoader(base, **kw)), _batches(PairLoader(stores["shards"], **kw)))
    storage.remove(storage.join(base, "views", "views-000000.tar"))
    with pytest.raises(DatagenError, match="views-000000.tar: named in .*, but not there"):
        PairLoader(base, **kw)


def test_same_markers_other_picture_is_a_counted_bad_sample(stores, tmp_path):
    """A view's bytes replaced in place by another view's, cut to its size and ended with FF D9: the
    size and the JPEG markers still agree, the picture is not the view's. The crc32 the row records
    (from views.parquet) says so."""
    d = _copy(stores["index"], tmp_path / "d")
    view, hit = _view_of(d)
    views = pq.read_table(d / "views.parquet").to_pylist()
    other = next(v for v in views if v["size"] > view["size"] and v["view_id"] != view["view_id"])
    with open(d / other["shard"], "rb") as f:
        f.seek(other["offset"])
        fake = f.read(view["size"] - 2) + b"\xff\xd9"
    data = bytearray((d / view["shard"]).read_bytes())
    data[view["offset"]:view["offset"] + view["size"]] = fake
    (d / view["shard"]).write_bytes(bytes(data))
    ld, got, msgs = _one_pass(d)
    assert not set(hit) & set(got) and ld.stats["bad_samples"] == len(hit) > 0
    assert all(any(f"sample {pid}: " in m and re.search(CRC, m) for m in msgs) for pid in hit)


@pytest.mark.parametrize("workers", [0, 2])
def test_hand_edited_rows_are_counted_bad_samples(stores, tmp_path, workers):
    """pairs.parquet edited by hand: a null offset, a null view shard, a NaN in a rotation, a view
    shard path that leaves the folder. Each is a counted, named bad sample, not a traceback."""
    d = _copy(stores["index"], tmp_path / "d")
    rows = _rows(d)
    train = [i for i, r in enumerate(rows) if r["split"] == "train"]
    edits = {train[2]: ("view1_offset", None, "offset None"), train[9]: ("view2_shard", None, "view shard None"),
             train[15]: ("rotation", None, "rotation holds nan"),
             train[30]: ("view1_shard", "../render/views/views-000000.tar", "not a path inside the dataset folder")}
    for i, (col, value, _) in edits.items():
        if col == "rotation":
            rows[i]["rotation"] = [float("nan")] + rows[i]["rotation"][1:]
        else:
            rows[i][col] = value
    _rewrite(d, rows)
    ld, got, msgs = _one_pass(d, num_workers=workers)
    assert ld.stats["bad_samples"] == len(edits) and len(got) == len(train)
    for i, (_, _, problem) in edits.items():
        pid = rows[i]["pair_id"]
        assert pid not in got and any(f"sample {pid}: " in m and problem in m for m in msgs), (pid, msgs)


def test_stops_with_one_line_when_repaired_under_it(stores, tmp_path):
    """The index store's rows carry the pair run's token: pairs.parquet replaced by a pairing with
    another seed (same row count, same shard plan) is seen at the first row read."""
    d = _copy(stores["index"], tmp_path / "d")
    ld = PairLoader(d, batch_size=4, image_size=32, num_workers=2, world_size=1)
    first = next(iter(ld))
    assert len(first["pair_id"]) == 4
    rows = _rows(d)
    for r in rows:  # what a re-pair writes into the same layout: other labels, its own token
        r["pair_run"], r["rel_yaw_bin"] = "0123456789abcdef", (r["rel_yaw_bin"] + 90) % 360
    import pyarrow as pa
    row = 0
    for path in _parts(d):  # the same parts and row groups: only the rows say it
        meta = pq.ParquetFile(path).metadata
        schema = pq.read_schema(path)
        with pq.ParquetWriter(path, schema) as w:
            for g in range(meta.num_row_groups):
                n = meta.row_group(g).num_rows
                w.write_table(pa.Table.from_pylist(rows[row:row + n], schema=schema))
                row += n
    assert row == len(rows)
    with pytest.raises(DatagenError, match=r"is from pair run '0123456789abcdef', the loader's is '[0-9a-f]{16}': .* "
                                           r"was re-paired while this loader read it") as e:
        list(ld)
    assert "\n" not in str(e.value)
