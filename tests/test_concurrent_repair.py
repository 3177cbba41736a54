"""A reader never mixes two versions of a dataset: `datagen pair --overwrite` in another process
while a PairLoader reads the same folder.

Every sample (and index-store row) carries its pair run's token (dataset.json `pair.run`); the
loader stops with one line (DatasetChanged) at the first sample of another run, at a shard gone
while dataset.json names another run, or at the next epoch's start. The oracle: each delivered
sample's labels are those the first pairing wrote for its pair id (pairs.parquet read with
pyarrow before the re-pair), and the re-pair's labels differ for most ids.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pyarrow.parquet as pq
import pytest

from datagen import DatagenError
from datagen.loader import PairLoader
from datagen.loader.sources import DatasetChanged, PairRun, check_run
from datagen.pairs.stage import pair_dataset
from datagen.views.render import render_dataset

from conftest import sample_dir

ROOT = Path(__file__).resolve().parents[1]
PAIR = dict(shard_size=8, test_pairs=10, workers=1, progress=False)
LABELS = ("rel_yaw_bin", "pitch1_bin", "pitch2_bin")
pytestmark = pytest.mark.filterwarnings("ignore:This DataLoader will create", "ignore::RuntimeWarning")


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("repair")
    panos = root / "panos"
    panos.mkdir()
    for name in ("interior", "city", "courtyard"):
        img = cv2.imread(str(sample_dir() / f"{name}.jpg"))
        cv2.imwrite(str(panos / f"{name}.jpg"), cv2.resize(img, (256, 128), interpolation=cv2.INTER_AREA))
    render_dataset(panos, root / "render", views_per_pano=12, size=64, panos_per_shard=1, workers=1, progress=False)
    return root / "render"


def _labels(d: Path) -> dict[str, tuple]:
    t = pq.read_table(d / "pairs.parquet", columns=["pair_id", "split", *LABELS]).to_pylist()
    return {r["pair_id"]: tuple(r[k] for k in LABELS) for r in t if r["split"] == "train"}


def _repair(d: Path, seed: int, store: str) -> subprocess.Popen:
    """`datagen pair DIR --overwrite --seed N` as its own process (the CLI, as a user runs it)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "datagen", "pair", str(d), "--overwrite", "--seed", str(seed), "--shard-size", "8",
           "--test-pairs", "10", "--workers", "1", "--store", store]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _delivered(batch) -> list[tuple[str, tuple]]:
    return [(pid, tuple(int(batch[k][i]) for k in LABELS)) for i, pid in enumerate(batch["pair_id"])]


@pytest.mark.parametrize("store", ["shards", "index"])
def test_repair_between_two_batches_stops_the_loader(rendered, tmp_path, store):
    """The re-pair runs to its end while the loader's epoch is open (its worker alive, mid-way)."""
    d = tmp_path / "d"
    shutil.copytree(rendered, d)
    pair_dataset(d, seed=0, store=store, **PAIR)
    old = _labels(d)
    ld = PairLoader(d, batch_size=2, image_size=32, shuffle=False, num_workers=1, world_size=1)
    it = iter(ld)
    got = _delivered(next(it))
    p = _repair(d, 1, store)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    new = _labels(d)
    assert sum(old.get(k) != v for k, v in new.items()) > len(new) // 2  # the two runs disagree
    with pytest.raises(DatasetChanged) as e:
        for _ in range(2):  # the rest of this epoch, then the next one's start
            for batch in it:
                got += _delivered(batch)
            it = iter(ld)
    message = str(e.value)
    assert "\n" not in message and "re-paired while this loader read it" in message and "new PairLoader" in message
    assert got and all(old[pid] == labels for pid, labels in got)  # only the first run's samples


def test_repair_while_reading_never_mixes(rendered, tmp_path):
    """The re-pair runs while the loader reads epoch after epoch: whatever the timing, every sample
    delivered is the first run's, and the loader stops with one line once the folder changed."""
    d = tmp_path / "d"
    shutil.copytree(rendered, d)
    pair_dataset(d, seed=0, **PAIR)
    old = _labels(d)
    ld = PairLoader(d, batch_size=2, image_size=32, num_workers=2, world_size=1)
    p = _repair(d, 1, "shards")
    got, stopped, t0 = [], None, time.monotonic()
    try:
        while stopped is None and time.monotonic() - t0 < 300:
            try:
                for batch in ld:
                    got += _delivered(batch)
            except DatagenError as e:
                stopped = e
    finally:
        out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    assert isinstance(stopped, DatasetChanged) and "\n" not in str(stopped), stopped
    assert got and all(old[pid] == labels for pid, labels in got)
    with pytest.raises(DatasetChanged, match="re-paired while this loader read it"):
        list(ld)  # and it stays stopped
    assert len(list(PairLoader(d, batch_size=2, image_size=32, num_workers=0, world_size=1))) > 0  # a new one reads


@pytest.mark.parametrize("store", ["shards", "index"])
def test_a_repair_marks_the_new_run_before_a_shard_goes(rendered, tmp_path, monkeypatch, store):
    """Every pair shard the re-pair removes goes after dataset.json records the new run as writing:
    a loader that finds a shard gone then reads the change and stops (DatasetChanged), instead of
    counting the shard corrupt and padding the epoch with repeats of the old run's samples."""
    from datagen.shards import manifest
    d = tmp_path / "d"
    shutil.copytree(rendered, d)
    pair_dataset(d, seed=0, **PAIR)
    old = manifest.read_dataset(d)["pair"]["run"]
    import datagen.pairs.stage as stage
    real, seen = stage.remove, []

    def remove(path):
        if str(path).endswith(".tar"):
            s = manifest.read_dataset(d)["pair"]
            seen.append((s["status"], s["run"] != old))
        return real(path)

    monkeypatch.setattr(stage, "remove", remove)
    pair_dataset(d, seed=1, overwrite=True, store=store, **PAIR)
    assert seen and set(seen) == {("writing", True)}, seen
    with pytest.raises(DatasetChanged, match="re-paired while this loader read it"):
        check_run(PairRun(str(d), old))
