"""pairs.parquet as a folder of parts (manifests/pairs.md): the Spark/Hive layout every reader takes
as one table, parts that do not depend on the units or workers, their sha256s in dataset.json, and
the single-file layout of an earlier datagen refused with one line."""
from __future__ import annotations

import hashlib
import json
import shutil
import subprocess

import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from datagen import FORMAT_VERSION, DatagenError
from datagen.loader import PairLoader
from datagen.pairs.stage import pair_dataset
from datagen.pairs.stats import dataset_stats
from datagen.shards import pairs as schema
from datagen.shards.pairs import read_pairs
from datagen.shards.verify import verify_dataset
from pair_support import KW, SMALL, copy_dir, parquet_bytes

SMALL_PARTS = dict(PART_ROWS=700, GROUP_ROWS=256)  # many parts and several row groups on the streets fixture


def small_parts(monkeypatch) -> None:
    for name, value in SMALL_PARTS.items():
        monkeypatch.setattr(schema, name, value)
    monkeypatch.setattr("datagen.pairs.outputs.GROUP_ROWS", SMALL_PARTS["GROUP_ROWS"])


@pytest.fixture(scope="module")
def paired(streets_dir, tmp_path_factory):
    """The streets fixture paired with the default parts (one a split) and with parts of 700 rows."""
    root = tmp_path_factory.mktemp("parts")
    one = copy_dir(streets_dir, root / "one")
    pair_dataset(one, workers=1, **SMALL, **KW)
    many = copy_dir(streets_dir, root / "many")
    with pytest.MonkeyPatch.context() as mp:
        small_parts(mp)
        pair_dataset(many, workers=1, **SMALL, **KW)  # in process: the patched sizes hold
    return one, many


def _record(d):
    return json.loads((d / "dataset.json").read_text())["pair"]["pairs_parquet"]


def test_parts_hold_the_rows_in_order_and_are_recorded(paired):
    one, many = paired
    t = read_pairs(one)
    split = t.column("split").to_pylist()
    n_train = split.count("train")
    assert 0 < n_train < len(split) and split == ["train"] * n_train + ["test"] * (len(split) - n_train)
    assert [p.name for p in sorted((one / "pairs.parquet").iterdir())] == ["part-00000.parquet", "part-00001.parquet"]
    names = [p.name for p in sorted((many / "pairs.parquet").iterdir())]
    want = -(-n_train // 700) + -(-(len(split) - n_train) // 700)
    assert names == [f"part-{k:05d}.parquet" for k in range(want)] and want >= 8
    # the same table whatever the parts: rows, columns, values and order
    assert read_pairs(many).equals(t)
    for d in (one, many):
        rec = _record(d)
        assert rec["rows"] == t.num_rows == sum(p["rows"] for p in rec["parts"])
        lines = ""
        for p in rec["parts"]:
            data = (d / p["path"]).read_bytes()
            assert p["size"] == len(data) and p["sha256"] == hashlib.sha256(data).hexdigest()
            pf = pq.ParquetFile(d / p["path"])
            assert pf.metadata.num_rows == p["rows"]
            meta = pf.schema_arrow.metadata
            assert meta[b"datagen_format_version"] == str(FORMAT_VERSION).encode() and meta[b"datagen_kind"] == b"pairs"
            assert len(set(pf.read(columns=["split"]).column("split").to_pylist())) == 1  # a part is of one split
            lines += f"{p['sha256']}  {p['path'].rsplit('/', 1)[1]}\n"
        assert rec["sha256"] == hashlib.sha256(lines.encode()).hexdigest()
    groups = pq.ParquetFile(many / "pairs.parquet" / "part-00000.parquet").metadata
    assert [groups.row_group(g).num_rows for g in range(groups.num_row_groups)] == [256, 256, 188]
    if shutil.which("sha256sum"):  # the folder's sha256 as the manifest says to compute it
        out = subprocess.run("sha256sum part-*.parquet | sha256sum", shell=True, cwd=many / "pairs.parquet",
                             capture_output=True, text=True, check=True).stdout.split()[0]
        assert out == _record(many)["sha256"]


def test_other_readers_see_one_table(paired):
    one, many = paired
    t = read_pairs(one).replace_schema_metadata(None)
    for d in (one, many):
        assert ds.dataset(d / "pairs.parquet", format="parquet").to_table().replace_schema_metadata(None).equals(t)
        assert pq.read_table(d / "pairs.parquet").replace_schema_metadata(None).equals(t)
    try:
        import pandas as pd
    except ImportError:
        pd = None  # not a datagen dependency; the check runs where it is installed
    if pd is not None:
        frame = pd.read_parquet(many / "pairs.parquet")
        assert frame["pair_id"].tolist() == t.column("pair_id").to_pylist()
        assert frame["angle_deg"].tolist() == t.column("angle_deg").to_pylist()
    try:
        import duckdb
    except ImportError:
        duckdb = None
    if duckdb is not None:
        ids = duckdb.sql(f"select pair_id from read_parquet('{many}/pairs.parquet/*.parquet')").fetchall()
        assert [r[0] for r in ids] == t.column("pair_id").to_pylist()


def test_a_changed_byte_missing_or_extra_part_is_reported(paired, tmp_path):
    _, many = paired
    # (the fixture's view shards are stand-ins, no tar: verify's view problems are not this test's)
    assert not [p for p in verify_dataset(many).problems if "pairs.parquet" in p]
    d = copy_dir(many, tmp_path / "d")
    part = d / "pairs.parquet" / "part-00003.parquet"
    data = bytearray(part.read_bytes())
    data[len(data) // 2] ^= 1
    part.write_bytes(bytes(data))
    assert "pairs.parquet/part-00003.parquet: corrupt: size or sha256 differs" in str(verify_dataset(d))
    part.unlink()
    assert "pairs.parquet/part-00003.parquet: missing" in str(verify_dataset(d))
    e = copy_dir(many, tmp_path / "e")
    shutil.copy(e / "pairs.parquet" / "part-00000.parquet", e / "pairs.parquet" / "part-99999.parquet")
    assert "part-99999.parquet: extra file" in str(verify_dataset(e))


def test_a_single_file_pairs_parquet_is_refused_with_the_fix(paired, tmp_path):
    one, _ = paired
    d = copy_dir(one, tmp_path / "d")
    table = pq.read_table(d / "pairs.parquet")
    shutil.rmtree(d / "pairs.parquet")
    pq.write_table(table, d / "pairs.parquet")  # the layout of an earlier datagen
    doc = json.loads((d / "dataset.json").read_text())
    rec = doc["pair"].pop("pairs_parquet")
    doc["pair"]["pairs_parquet_sha256"] = rec["sha256"]
    (d / "dataset.json").write_text(json.dumps(doc))
    line = r"pairs.parquet: a single file, the layout before pairs.parquet became a folder of parts; rerun `datagen pair"
    for read in (read_pairs, lambda x: PairLoader(x, num_workers=0), lambda x: dataset_stats(x, write_png=False)):
        with pytest.raises(DatagenError, match=line) as err:
            read(d)
        assert "\n" not in str(err.value)
    assert "a single file, the layout before" in str(verify_dataset(d))
    # pairing again replaces it with the parts: the same table
    pair_dataset(d, workers=1, **SMALL, **KW)
    assert (d / "pairs.parquet").is_dir() and parquet_bytes(d) == parquet_bytes(one)
