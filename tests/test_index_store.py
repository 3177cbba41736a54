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
from pair_support import rewrite_pairs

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
    # one worker each: the worker count is tested elsewhere, and each pool's start costs ~1 s
    cli("synth", "--out", root / "src", "--n-panos", 8, "--width", 128, "--workers", 1)
    cli("render", "--out", root / "shards", "--panoramas", root / "src" / "catalog.csv", "--views-per-pano", 6,
        "--size", 32, "--workers", 1, "--panos-per-shard", 3)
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
    assert rep.samples == pq.read_table(index / "pairs.parquet").num_rows + pq.read_metadata(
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
    """Rewrite pairs.parquet with `change` applied and record its parts' new sha256s (as a tool would)."""
    t = pq.read_table(d / "pairs.parquet")
    cols = t.to_pydict()
    change(cols)
    rewrite_pairs(d, pa.table(cols, schema=t.schema))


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


def test_index_pairing_refuses_a_resized_view_shard_and_verify_a_changed_one(stores, tmp_path):
    """The index store reads no image byte: a view shard of another size stops it; one changed in
    place is verify's to find (sha256), and the loader's (JPEG markers, docs/loader.md)."""
    d = Path(shutil.copytree(stores[0], tmp_path / "d"))
    shard = sorted((d / "views").glob("*.tar"))[1]
    data = shard.read_bytes()
    shard.write_bytes(data + b"\0" * 512)
    r = cli(*PAIR[:1], d, *PAIR[1:], "--store", "index", "--overwrite", check=False)
    assert r.returncode == 2 and f"{shard.name}: changed since render: {len(data) + 512} bytes" in r.stderr, r.stderr
    flipped = bytearray(data)
    flipped[2000] ^= 0x40
    shard.write_bytes(bytes(flipped))
    cli(*PAIR[:1], d, *PAIR[1:], "--store", "index", "--overwrite")
    rep = verify_dataset(d)
    assert not rep.ok and any(shard.name in line and "sha256" in line for line in str(rep).splitlines()), str(rep)


def _losses(run: Path) -> list:
    return [{k: v for k, v in json.loads(line).items() if k.startswith("loss")}
            for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_train_and_eval_read_the_index_store(stores, tmp_path):
    """The same batches from both stores: the same losses and the same evaluation (in process)."""
    from typer.testing import CliRunner
    from datagen.cli import app
    shards, index = stores
    runner, runs, tables = CliRunner(), {}, []
    for d in (shards, index):
        runs[d.name] = run = tmp_path / f"run-{d.name}"
        r = runner.invoke(app, ["train", str(d), "--out", str(run), "--steps", "1", "--batch-size", "4",
                                "--image-size", "64", "--workers", "0", "--checkpoint-every", "0", "--device", "cpu",
                                "--width", "0.125"])  # the reduced-width encoder: plumbing, not learning
        assert r.exit_code == 0, r.output
    a, b = _losses(runs["shards"]), _losses(runs["index"])
    assert len(a) >= 1 and a == b
    for d in (shards, index):
        out = tmp_path / f"eval-{d.name}.json"
        r = runner.invoke(app, ["eval", str(runs["shards"]), str(d), "--workers", "0", "--device", "cpu",
                                "--json", str(out)])
        assert r.exit_code == 0, r.output
        t = json.loads(out.read_text())
        assert t.pop("data") == str(d)
        tables.append(t)
    assert tables[0]["n"] == 20 and tables[0] == tables[1]


def test_sift_baseline_reads_the_index_store(stores):
    from datagen.training.baseline import read_samples, sift_baseline
    shards, index = stores
    a, b = list(read_samples(shards)), list(read_samples(index))
    assert len(a) == 20 and a == b
    pa_, pb = {}, {}
    assert sift_baseline(shards, per_pair=pa_) == sift_baseline(index, per_pair=pb)
    assert str(pa_) == str(pb)


def test_store_change_refusal_names_both_stores(stores, tmp_path):
    """Re-pairing a shard-store folder as an index store without --overwrite: the one-line refusal
    names the stores ('shards' -> 'index'), not None (the shard store records no `store`)."""
    d = Path(shutil.copytree(stores[0], tmp_path / "d"))
    r = cli(*PAIR[:1], d, *PAIR[1:], "--store", "index", check=False)
    assert r.returncode == 2 and "already holds different pair data (store: 'shards' -> 'index')" in r.stderr, r.stderr
    d = Path(shutil.copytree(stores[1], tmp_path / "i"))
    r = cli(*PAIR[:1], d, *PAIR[1:], check=False)
    assert r.returncode == 2 and "(store: 'index' -> 'shards')" in r.stderr, r.stderr
