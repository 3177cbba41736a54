"""verify: a clean dataset passes; each kind of damage is named; the CLI exits non-zero."""
from __future__ import annotations

import json
import re
import zlib
import shutil
import subprocess
import sys

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from datagen import DatagenError
from datagen.cli import app
from datagen.shards.tar import read_shard, write_shard
from datagen.shards.verify import verify_dataset
from conftest import SAMPLE_PANORAMAS as PANORAMAS


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    from datagen.pairs.stage import pair_dataset
    from datagen.views.render import render_dataset
    d = tmp_path_factory.mktemp("verify") / "ds"
    panos = sorted(PANORAMAS.glob("*.jpg"))[:2]
    src = d.parent / "panos"
    src.mkdir()
    for p in panos:
        shutil.copy(p, src / p.name)
    render_dataset(src, d, views_per_pano=4, size=64, panos_per_shard=1, workers=1, progress=False)
    pair_dataset(d, test_pairs=2, shard_size=3, workers=1, progress=False)
    return d


@pytest.fixture
def ds(built, tmp_path):
    d = tmp_path / "ds"
    shutil.copytree(built, d)
    return d


def _doc(d):
    return json.loads((d / "dataset.json").read_text())


def _rerecord(d, section, rel, info):
    """Make dataset.json agree with a rewritten shard, so only the damage under test shows."""
    doc = _doc(d)
    for s in doc[section]["shards"]:
        if s["path"] == rel:
            s.update(size=info.size, sha256=info.sha256)
    (d / "dataset.json").write_text(json.dumps(doc))


def test_clean_dataset_passes(ds):
    r = verify_dataset(ds, deep=True)
    assert r.ok, str(r)
    views = pq.read_table(ds / "views.parquet").num_rows
    pairs = pq.read_table(ds / "pairs.parquet").num_rows
    assert r.samples == views + pairs and r.images == views + 2 * pairs == r.decoded
    assert r.shards == len(_doc(ds)["render"]["shards"]) + len(_doc(ds)["pair"]["shards"])


def test_truncated_shard(ds):
    p = ds / "views" / "views-000001.tar"
    p.write_bytes(p.read_bytes()[:3000])
    r = verify_dataset(ds)
    assert not r.ok
    assert any(x.startswith("views/views-000001.tar: truncated") for x in r.problems), r.problems
    assert all("views-000001" in x for x in r.problems)


def test_deleted_shard(ds):
    (ds / "pairs" / "train-000000.tar").unlink()
    r = verify_dataset(ds)
    assert [x for x in r.problems] == [x for x in r.problems if "pairs/train-000000.tar" in x]
    assert any("missing shard" in x for x in r.problems)


def test_flipped_byte(ds):
    """One bit inside a JPEG's entropy data: markers, sizes and offsets all still agree."""
    p = ds / "views" / "views-000000.tar"
    rows = pq.read_table(ds / "views.parquet").to_pylist()
    row = next(r for r in rows if r["shard"] == "views/views-000000.tar")
    data = bytearray(p.read_bytes())
    data[row["offset"] + row["size"] // 2] ^= 0x01
    p.write_bytes(bytes(data))
    r = verify_dataset(ds)
    assert r.problems[0] == "views/views-000000.tar: corrupt: sha256 differs from the one recorded at write time"
    # the crc32 names the very view (the sha256 only the shard)
    assert len(r.problems) == 2 and re.fullmatch(rf"views/views-000000.tar: {row['view_id']}.jpg: crc32 [0-9a-f]{{8}}, "
                                                 r"its manifest records [0-9a-f]{8}: other bytes than the view it names",
                                                 r.problems[1])


def test_manifest_row_without_its_sample(ds):
    rel = "views/views-000000.tar"
    samples = read_shard(ds / rel)
    dropped = samples[1][0]
    info = write_shard(ds / rel, samples[:1] + samples[2:])
    _rerecord(ds, "render", rel, info)
    r = verify_dataset(ds)
    assert f"{rel}: manifest row {dropped} without its sample ({dropped}.jpg not in the shard)" in r.problems
    assert not any("corrupt" in x or "truncated" in x for x in r.problems)


def test_pair_row_without_its_sample(ds):
    rel = "pairs/train-000000.tar"
    samples = read_shard(ds / rel)
    info = write_shard(ds / rel, samples[:-1])
    _rerecord(ds, "pair", rel, info)
    r = verify_dataset(ds)
    assert f"{rel}: manifest row {samples[-1][0]} without its sample" in r.problems


def test_extra_shard_and_stale_temporary(ds):
    shutil.copy(ds / "views" / "views-000000.tar", ds / "views" / "views-000099.tar")
    (ds / "views" / "views-000007.tar.tmp-x1y2").write_bytes(b"killed mid-write")
    r = verify_dataset(ds)
    assert r.problems == ["views/views-000099.tar: extra shard: in no manifest"]
    assert any("views-000007.tar.tmp-x1y2" in w for w in r.warnings)


def test_deep_decodes(ds):
    """A JPEG with intact markers and matching checksums that does not decode: only --deep sees it."""
    rel = "views/views-000000.tar"
    samples = read_shard(ds / rel)
    key, parts = samples[0]
    jpg = parts["jpg"]
    parts["jpg"] = jpg[:2] + bytes(len(jpg) - 4) + jpg[-2:]  # same size: offsets still agree
    info = write_shard(ds / rel, samples)
    _rerecord(ds, "render", rel, info)
    assert any(f"{key}.jpg: crc32" in p for p in verify_dataset(ds).problems)
    t = pq.read_table(ds / "views.parquet")  # its crc32 recorded too
    crc = [zlib.crc32(parts["jpg"]) if v == key else c for v, c in zip(t["view_id"].to_pylist(), t["crc32"].to_pylist())]
    pq.write_table(t.set_column(t.schema.get_field_index("crc32"), "crc32", pa.array(crc, pa.int64())),
                   ds / "views.parquet")
    assert verify_dataset(ds).ok
    r = verify_dataset(ds, deep=True)
    assert r.problems == [f"{rel}: {key}.jpg: JPEG does not decode"]


def test_cli_exit_codes(ds, tmp_path):
    cmd = [sys.executable, "-c", "from datagen.cli import app; app()", "verify"]
    ok = subprocess.run(cmd + [str(ds)], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0 and ok.stdout.startswith("OK:"), ok.stdout + ok.stderr
    (ds / "views" / "views-000000.tar").unlink()
    bad = subprocess.run(cmd + [str(ds)], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1 and "views/views-000000.tar: missing shard" in bad.stdout
    none = subprocess.run(cmd + [str(tmp_path / "nothing")], capture_output=True, text=True, timeout=120)
    assert none.returncode == 2 and "error:" in none.stderr


def test_not_a_dataset(tmp_path):
    with pytest.raises(DatagenError, match="no datagen dataset"):
        verify_dataset(tmp_path)


@pytest.mark.parametrize("stage,change", [("render", None), ("render", "writing"), ("pair", "writing"),
                                          ("pair", None)])
def test_unfinished_stage_is_a_problem(ds, stage, change):
    """A stage without a finished section in dataset.json: its outputs are vouched for by nothing."""
    doc = _doc(ds)
    if change is None:
        del doc[stage]
    else:
        doc[stage]["status"] = change
    (ds / "dataset.json").write_text(json.dumps(doc))
    r = verify_dataset(ds)
    assert f"dataset.json: the {stage} stage did not finish" in "\n".join(r.problems), r.problems
    assert not r.ok
    res = CliRunner().invoke(app, ["verify", str(ds)])  # (the exit codes from a real process: test_cli_exit_codes)
    assert res.exit_code == 1 and f"the {stage} stage did not finish" in res.stdout, res.output


def test_render_only_dataset_needs_no_pair_section(built, tmp_path):
    d = tmp_path / "ds"
    shutil.copytree(built, d)
    shutil.rmtree(d / "pairs")
    shutil.rmtree(d / "pairs.parquet")
    doc = _doc(d)
    del doc["pair"]
    (d / "dataset.json").write_text(json.dumps(doc))
    r = verify_dataset(d)
    assert r.ok, str(r)


def test_file_url(ds):
    """file:// is a local folder, as for pair, eval and the loader."""
    assert verify_dataset(f"file://{ds}").ok
    cmd = [sys.executable, "-c", "from datagen.cli import app; app()", "verify", f"file://{ds}"]
    ok = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0 and ok.stdout.startswith("OK:"), ok.stdout + ok.stderr


def test_shard_paths_outside_the_folder_are_not_read(ds, tmp_path):
    """A manifest naming a shard outside DIR (a hand-edited views.parquet): reported, never opened."""
    import pyarrow as pa
    outside = tmp_path / "outside.tar"
    outside.write_bytes(b"x" * 10240)
    t = pq.read_table(ds / "views.parquet")
    rel = f"../{outside.name}" if outside.parent == ds.parent else "../../outside.tar"
    shards = t["shard"].to_pylist()
    shards[0] = rel
    pq.write_table(t.set_column(t.schema.get_field_index("shard"), "shard", pa.array(shards)), ds / "views.parquet")
    r = verify_dataset(ds)
    assert f"{rel}: not a path inside the dataset folder (not read)" in r.problems
