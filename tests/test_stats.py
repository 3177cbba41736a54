"""`datagen stats` counts and histogram PNG; `datagen preview` sheet and crop footprints."""
from __future__ import annotations

from collections import Counter

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from datagen import DatagenError
from datagen.cli import app
from datagen.pairs.stage import pair_dataset
from datagen.pairs.preview import footprint, preview_pairs
from datagen.pairs.stats import dataset_stats

from test_pair import make_views_dir, street


@pytest.fixture(scope="module")
def paired(tmp_path_factory):
    d = make_views_dir(tmp_path_factory.mktemp("st"), street(n=6, scenes=3), views_per_pano=8, size=48,
                       render=True)
    pair_dataset(d, max_translation=10, pairs_per_pano=10, cross_pairs_per_pano=6, test_pairs=15,
                 shard_size=25, workers=1, progress=False)
    return d


def test_stats_counts_and_png(paired, tmp_path):
    png = tmp_path / "s.png"
    res = CliRunner().invoke(app, ["stats", str(paired), "--png", str(png)])
    assert res.exit_code == 0, res.output
    recs = pq.read_table(paired / "pairs.parquet").to_pylist()
    want = Counter((r["split"], "same" if r["pano1"] == r["pano2"] else "cross", r["overlap"]) for r in recs)
    s = dataset_stats(paired, write_png=False)
    for (split, kind, ov), n in want.items():
        assert s.counts[split][kind][ov] == n
    assert s.total() == len(recs) and s.total(kind="cross") > 0 and s.total(kind="same") > 0
    lines = {tuple(l.split()[:2]): l.split()[2:] for l in res.output.splitlines()}
    assert lines[("train", "cross")][-1] == str(s.total(split="train", kind="cross"))
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 400 and img.shape[1] > 800
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 3  # something was drawn
    dataset_stats(paired)
    assert (paired / "stats.png").exists()


def test_stats_missing(tmp_path):
    with pytest.raises(DatagenError, match=r"pairs\.parquet: does not exist"):
        dataset_stats(tmp_path)


def test_footprint_geometry():
    W, H = 1024, 512
    # yaw is relative to the heading; zero tilt: the footprint in the panorama does not depend on heading
    for heading in (0.0, 73.0):
        v = dict(width=64, height=64, fov_deg=90.0, yaw_deg=30.0, pitch_deg=0.0, roll_deg=0.0,
                 heading_deg=heading, pano_pitch_deg=0.0, pano_roll_deg=0.0)
        u, vv = footprint(v, W, H, per_edge=4)
        # border points: top edge starts at the top-left corner; index 2 is the top-edge middle
        def pix(lon, lat):
            return (lon + 180) / 360 * W - 0.5, (90 - lat) / 180 * H - 0.5
        np.testing.assert_allclose((u[2], vv[2]), pix(30.0, 45.0), atol=1e-6)     # top middle
        np.testing.assert_allclose((u[6], vv[6]), pix(75.0, 0.0), atol=1e-6)      # right middle
        np.testing.assert_allclose((u[10], vv[10]), pix(30.0, -45.0), atol=1e-6)  # bottom middle
        np.testing.assert_allclose((u[14], vv[14]), pix(-15.0, 0.0), atol=1e-6)   # left middle


def test_preview_sheet(paired, tmp_path):
    out = tmp_path / "p.png"
    res = CliRunner().invoke(app, ["preview", str(paired), "--out", str(out), "--n", "3"])
    assert res.exit_code == 0, res.output
    img = cv2.imread(str(out))
    assert img.shape[0] == 3 * 256 and img.shape[1] == 2 * 256 + 2 * 512
    # the outlines are drawn in the view colours on the panorama part
    pano_part = img[:, 512:]
    amber = np.all(np.abs(pano_part.astype(int) - (0, 200, 255)) < 30, axis=-1)
    assert amber.sum() > 100
    recs = pq.read_table(paired / "pairs.parquet").to_pylist()
    cross = next(r["pair_id"] for r in recs if r["pano1"] != r["pano2"])
    preview_pairs(paired, tmp_path / "one.png", pair_ids=[cross])
    assert cv2.imread(str(tmp_path / "one.png")).shape[0] == 256
    with pytest.raises(DatagenError, match="no pair"):
        preview_pairs(paired, tmp_path / "x.png", pair_ids=["nope"])


def test_stats_counts_equal_the_pair_stage_record(paired):
    """`stats` and `pair` count with one function; both agree with a count from the rows."""
    from datagen.shards import manifest
    recs = pq.read_table(paired / "pairs.parquet").to_pylist()
    s = dataset_stats(paired, write_png=False)
    assert s.counts == manifest.read_dataset(paired)["pair"]["counts"]
    assert sum(n for kinds in s.counts.values() for ov in kinds.values() for n in ov.values()) == len(recs)
