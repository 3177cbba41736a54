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

from pair_support import make_views_dir, street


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
    # the first panel (top left) is the relative yaw's histogram: its train bars are the train
    # pairs' shares per 5-degree bin, counted here from pairs.parquet, on the scale of the largest
    # share of either split
    share = {}
    for split in ("train", "test"):
        yaw = [r["rel_yaw_deg"] for r in recs if r["split"] == split]
        share[split] = np.histogram(np.clip(yaw, -180, 180), bins=np.linspace(-180, 180, 73))[0] / len(yaw)
    want = share["train"] / max(share["train"].max(), share["test"].max()) * PLOT_H
    assert np.abs(train_bar_heights(img[:300, :640], 72) - want).max() <= 1.0
    dataset_stats(paired)
    assert (paired / "stats.png").exists()


PLOT_LEFT, PLOT_TOP, PLOT_W, PLOT_H = 50, 30, 580, 230  # a 640 x 300 panel's plot area


def train_bar_heights(panel: np.ndarray, bins: int) -> np.ndarray:
    """Height in pixels of the train-coloured bar at each bin's middle column (0 where none)."""
    from datagen.pairs.stats import SPLIT_COLOURS
    heights = []
    for i in range(bins):
        x = PLOT_LEFT + int(round((i + 0.5) * PLOT_W / bins))
        col = panel[PLOT_TOP:PLOT_TOP + PLOT_H + 1, x]
        rows = np.flatnonzero(np.all(col == SPLIT_COLOURS["train"], axis=-1))
        heights.append(PLOT_H - rows.min() if rows.size else 0)
    return np.array(heights, float)


def test_histogram_bars_are_the_shares_per_bin():
    """Hand-made values: shares 1/4, 1/2, 0, 1/4 over four bins; the tallest bar spans the plot."""
    from datagen.pairs.stats import histogram_panel
    img = histogram_panel({"train": np.array([0.5, 1.5, 1.5, 3.5])}, 0, 4, 4, "t")
    np.testing.assert_allclose(train_bar_heights(img, 4), [PLOT_H / 2, PLOT_H, 0, PLOT_H / 2], atol=1.0)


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


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """A real render (panoramas.parquet records each panorama's sha256) and its pairs; the
    panoramas are copies the tests may change."""
    from conftest import sample_dir
    from datagen.views.render import render_dataset

    root = tmp_path_factory.mktemp("pv")
    panos = root / "panos"
    panos.mkdir()
    for name in ("interior", "city"):
        img = cv2.imread(str(sample_dir() / f"{name}.jpg"))
        cv2.imwrite(str(panos / f"{name}.jpg"), cv2.resize(img, (256, 128), interpolation=cv2.INTER_AREA))
    render_dataset(panos, root / "d", views_per_pano=6, size=48, workers=1, progress=False)
    pair_dataset(root / "d", pairs_per_pano=6, test_pairs=2, test_scenes="city", shard_size=10, workers=1,
                 progress=False)
    return root


def test_preview_refuses_a_panorama_changed_since_render(rendered, tmp_path):
    """The footprints would be drawn on another picture: refused with one line naming the file."""
    import shutil

    d = tmp_path / "d"
    shutil.copytree(rendered / "d", d)
    res = CliRunner().invoke(app, ["preview", str(d), "--out", str(tmp_path / "ok.png"), "--n", "2"])
    assert res.exit_code == 0, res.output
    pano = rendered / "panos" / "interior.jpg"
    saved = pano.read_bytes()
    try:
        img = cv2.imread(str(pano))
        cv2.imwrite(str(pano), cv2.flip(img, 1))  # the same size, another picture
        res = CliRunner().invoke(app, ["preview", str(d), "--out", str(tmp_path / "p.png"), "--n", "2"])
    finally:
        pano.write_bytes(saved)
    assert res.exit_code == 2 and "interior.jpg: panorama 'interior' changed since render" in res.output, res.output
    assert not (tmp_path / "p.png").exists()


def test_preview_checks_the_crops_it_reads(rendered, tmp_path):
    """One byte changed inside a view's JPEG (it still decodes): the crc32 refuses it."""
    import shutil

    d = tmp_path / "d"
    shutil.copytree(rendered / "d", d)
    pair = pq.read_table(d / "pairs.parquet").to_pylist()[0]
    v = next(r for r in pq.read_table(d / "views.parquet").to_pylist() if r["view_id"] == pair["view1"])
    data = bytearray((d / v["shard"]).read_bytes())
    data[v["offset"] + v["size"] // 2] ^= 0x04
    (d / v["shard"]).write_bytes(bytes(data))
    res = CliRunner().invoke(app, ["preview", str(d), "--out", str(tmp_path / "p.png"), "--pair-id", pair["pair_id"]])
    assert res.exit_code == 2 and f"view {v['view_id']} at offset {v['offset']}: crc32" in res.output, res.output


def test_stats_and_preview_take_file_urls_and_refuse_an_unfinished_pair_stage(rendered, tmp_path):
    import json
    import shutil

    d = tmp_path / "d"
    shutil.copytree(rendered / "d", d)
    for cmd in (["stats", f"file://{d}", "--png", f"file://{tmp_path / 's.png'}"],
                ["preview", f"file://{d}", "--out", f"file://{tmp_path / 'p.png'}", "--n", "1"]):
        res = CliRunner().invoke(app, cmd)
        assert res.exit_code == 0, res.output
    assert (tmp_path / "s.png").exists() and (tmp_path / "p.png").exists()
    doc = json.loads((d / "dataset.json").read_text())
    doc["pair"]["status"] = "writing"
    (d / "dataset.json").write_text(json.dumps(doc))
    for cmd in (["stats", str(d)], ["preview", str(d), "--out", str(tmp_path / "q.png")]):
        res = CliRunner().invoke(app, cmd)
        assert res.exit_code == 2 and "the pair stage did not finish (status 'writing')" in res.output, res.output
