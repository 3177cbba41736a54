"""`datagen pair --store index` through the CLI: the same pairs as the shard store, each view's
bytes where the pair row says, and verify/stats/preview/export reading it as a user would."""
from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from datagen.shards.verify import verify_dataset

INDEX_COLUMNS = ("view1_shard", "view1_offset", "view1_size", "view2_shard", "view2_offset", "view2_size")
PAIR = ["pair", "--max-translation", "10", "--test-pairs", "20", "--shard-size", "50", "--workers", "2",
        "--seed", "5"]


def cli(*args, check=True):
    r = subprocess.run([sys.executable, "-m", "datagen", *map(str, args)], capture_output=True, text=True)
    if check and r.returncode:
        raise AssertionError(f"datagen {' '.join(map(str, args))}: rc {r.returncode}\n{r.stdout}\n{r.stderr}")
    return r


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("index")
    cli("synth", "--out", root / "src", "--n-panos", 8, "--width", 128, "--workers", 2)
    cli("render", "--out", root / "shards", "--panoramas", root / "src" / "catalog.csv", "--views-per-pano", 6,
        "--size", 32, "--workers", 2, "--panos-per-shard", 3)
    shutil.copytree(root / "shards", root / "index")
    cli(*PAIR[:1], root / "shards", *PAIR[1:])
    r = cli(*PAIR[:1], root / "index", *PAIR[1:], "--store", "index")
    assert "0 shards" in r.stdout
    return root / "shards", root / "index"


@pytest.fixture
def index_copy(stores, tmp_path):
    return Path(shutil.copytree(stores[1], tmp_path / "ix"))


def _tar_members(path: Path) -> dict[str, bytes]:
    with tarfile.open(path) as t:  # the standard library's reader: shares no code with datagen's
        return {m.name: t.extractfile(m).read() for m in t.getmembers() if m.isfile()}


def test_same_pairs_and_bytes_as_the_shard_store(stores):
    shards, index = stores
    a = pq.read_table(shards / "pairs.parquet")
    b = pq.read_table(index / "pairs.parquet")
    assert b.column_names == a.column_names + list(INDEX_COLUMNS)
    assert b.select(a.column_names).equals(a)
    assert a.num_rows > 100 and not list((index / "pairs").glob("*.tar"))
    doc = json.loads((index / "dataset.json").read_text())["pair"]
    assert doc["params"]["store"] == "index" and doc["planned_shards"] == len(list((shards / "pairs").glob("*.tar")))
    assert {r["path"] for r in doc["view_shards"]} == set(b.column("view1_shard").to_pylist()
                                                         + b.column("view2_shard").to_pylist())
    members = {}
    for tar in (shards / "pairs").glob("*.tar"):
        members.update(_tar_members(tar))
    t = b.to_pydict()
    blobs = {}
    for k, pid in enumerate(t["pair_id"]):
        for j in "12":
            sh = t[f"view{j}_shard"][k]
            if sh not in blobs:
                blobs[sh] = (index / sh).read_bytes()
            off, size = t[f"view{j}_offset"][k], t[f"view{j}_size"][k]
            assert blobs[sh][off:off + size] == members[f"{pid}.img{j}.jpg"], (pid, j)


def test_verify_stats_preview_export(stores, tmp_path):
    shards, index = stores
    rep = verify_dataset(index)
    assert rep.ok, str(rep)
    assert rep.samples == pq.read_metadata(index / "pairs.parquet").num_rows + pq.read_metadata(
        index / "views.parquet").num_rows
    assert cli("stats", index).stdout.splitlines()[:6] == cli("stats", shards).stdout.splitlines()[:6]
    cli("preview", index, "--out", tmp_path / "p.png", "--n", 2)
    assert (tmp_path / "p.png").stat().st_size > 1000
    digests = []
    for d in (shards, index):
        cli("export", "extremerotation", d, "--dest", tmp_path / d.name)
        digests.append({str(p.relative_to(tmp_path / d.name)): hashlib.sha256(p.read_bytes()).hexdigest()
                        for p in sorted((tmp_path / d.name).rglob("*")) if p.is_file()})
    assert digests[0] == digests[1] and len(digests[0]) > 10


def _rewrite_pairs(d: Path, change) -> None:
    """Rewrite pairs.parquet with `change` applied and record its new sha256 (as a tool would)."""
    t = pq.read_table(d / "pairs.parquet")
    cols = t.to_pydict()
    change(cols)
    pq.write_table(pa.table(cols, schema=t.schema), d / "pairs.parquet")
    doc = json.loads((d / "dataset.json").read_text())
    doc["pair"]["pairs_parquet_sha256"] = hashlib.sha256((d / "pairs.parquet").read_bytes()).hexdigest()
    (d / "dataset.json").write_text(json.dumps(doc))


def test_verify_names_a_wrong_offset(index_copy):
    _rewrite_pairs(index_copy, lambda c: c["view2_offset"].__setitem__(3, c["view2_offset"][3] + 512))
    rep = verify_dataset(index_copy)
    assert not rep.ok
    assert any("view2" in line and "views.parquet says" in line for line in str(rep).splitlines()), str(rep)


def test_verify_names_a_view_shard_changed_since_pairing(index_copy):
    doc = json.loads((index_copy / "dataset.json").read_text())
    rec = doc["pair"]["view_shards"][0]
    rec["sha256"] = "0" * 64
    (index_copy / "dataset.json").write_text(json.dumps(doc))
    rep = verify_dataset(index_copy)
    assert not rep.ok and any(rec["path"] in line and "changed since pairing" in line for line in str(rep).splitlines())


def test_verify_names_a_pair_shard_in_an_index_dataset(index_copy, stores):
    (index_copy / "pairs").mkdir(exist_ok=True)
    shutil.copy(next((stores[0] / "pairs").glob("*.tar")), index_copy / "pairs")
    rep = verify_dataset(index_copy)
    assert not rep.ok and "a pair shard in an index dataset" in str(rep)


def test_index_pairing_refuses_a_changed_view_shard(stores, tmp_path):
    d = Path(shutil.copytree(stores[0], tmp_path / "d"))
    shard = sorted((d / "views").glob("*.tar"))[1]
    data = bytearray(shard.read_bytes())
    data[2000] ^= 0x40
    shard.write_bytes(bytes(data))
    r = cli(*PAIR[:1], d, *PAIR[1:], "--store", "index", "--overwrite", check=False)
    assert r.returncode == 2 and f"{shard.name}: changed since render" in r.stderr, r.stderr
