"""render, pair, verify and the loader against a real S3 API (moto's server, local)."""
from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys

import pytest

from datagen import DatagenError, storage
from datagen.loader.pairloader import PairLoader
from datagen.pairs.stage import pair_dataset
from datagen.views.render import render_dataset
from datagen.shards.verify import verify_dataset
from conftest import SAMPLE_PANORAMAS as PANORAMAS

DATAGEN = [sys.executable, "-c", "from datagen.cli import app; app()"]
RENDER = dict(views_per_pano=4, size=64, panos_per_shard=1, progress=False)
PAIR = dict(test_pairs=2, shard_size=4, progress=False)


def _files(root: str, rels=("views", "pairs", "pairs.parquet")) -> dict[str, str]:
    """sha256 of every shard, of views.parquet and of pairs.parquet's parts (dataset.json names the
    catalog's location)."""
    out = {}
    for sub in rels:
        for n in storage.listdir(storage.join(root, sub)):
            out[f"{sub}/{n}"] = hashlib.sha256(storage.read_bytes(storage.join(root, sub, n))).hexdigest()
    for n in ("views.parquet",):
        out[n] = hashlib.sha256(storage.read_bytes(storage.join(root, n))).hexdigest()
    return out


@pytest.fixture
def panos(bucket, tmp_path):
    local = tmp_path / "panos"
    local.mkdir()
    for p in sorted(PANORAMAS.glob("*.jpg"))[:2]:
        shutil.copy(p, local / p.name)
        storage.write_bytes(f"{bucket}/panos/{p.name}", p.read_bytes())
    return f"{bucket}/panos", local


def test_pipeline_on_s3_matches_local(bucket, panos, tmp_path):
    remote_panos, local_panos = panos
    out = f"{bucket}/run/ds"
    s = render_dataset(remote_panos, out, workers=2, **RENDER)  # pool workers write to S3
    assert s.views == 8 and s.out == out
    r = subprocess.run(DATAGEN + ["pair", out, "--test-pairs", "2", "--shard-size", "4", "--workers", "1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert storage.exists(f"{out}/pairs.parquet") and storage.listdir(f"{out}/pairs")

    local = tmp_path / "local"
    render_dataset(local_panos, local, workers=1, **RENDER)
    pair_dataset(local, workers=1, **PAIR)
    assert _files(out) == _files(str(local))  # same bytes on S3 as on disk

    report = verify_dataset(out, deep=True)
    assert report.ok and report.shards == len(_files(out, ("views", "pairs"))) - 1, str(report)

    # the loader streams the shards from S3 and gives the same batches as from disk
    a = PairLoader(out, split="train", batch_size=2, image_size=32, num_workers=0, shuffle=False, normalize=False)
    b = PairLoader(str(local), split="train", batch_size=2, image_size=32, num_workers=0, shuffle=False,
                   normalize=False)
    got, want = list(a), list(b)
    assert len(got) == len(want) == len(a) > 0
    for x, y in zip(got, want):
        for k in x:
            if hasattr(x[k], "shape"):
                assert (x[k] == y[k]).all(), k

    # damage on S3 is found too
    storage.remove(f"{out}/views/views-000001.tar")
    assert any("views/views-000001.tar: missing shard" in p for p in verify_dataset(out).problems)


def test_csv_catalog_on_s3_and_ray_writes(bucket, panos, ray_session):
    remote_panos, _ = panos
    names = storage.listdir(remote_panos)
    storage.write_text(f"{bucket}/cat/catalog.csv",
                       "pano_id,path\n" + "".join(f"p{i},../panos/{n}\n" for i, n in enumerate(names)))
    out = f"{bucket}/ray/ds"
    render_dataset(f"{bucket}/cat/catalog.csv", out, workers=2, executor="ray", **RENDER)
    pair_dataset(out, workers=2, executor="ray", **PAIR)
    assert verify_dataset(out).ok
    doc = storage.read_bytes(f"{out}/dataset.json").decode()
    assert f"{bucket}/cat/catalog.csv" in doc


def test_missing_remote_panorama_is_a_clear_error(bucket):
    storage.write_text(f"{bucket}/c.csv", "pano_id,path\na,nothere.jpg\n")
    with pytest.raises(DatagenError, match="nothere.jpg"):
        render_dataset(f"{bucket}/c.csv", f"{bucket}/o", workers=1, **RENDER)
    assert storage.listdir(f"{bucket}/o/views") == []
