"""The order of pairs is a random permutation, independent of every label, whatever the mix.

A streaming loader shuffles only locally, so shards and runs of consecutive pairs must look like
random draws of their split. The statistics are tested like rows: for each overlap mix, each
store, one unit and many, the chi-square tests of datagen.shards.order (overlap class, same/cross,
scene, panorama, angle, translation across shards and across runs) and the largest standardised
count of one category in one block stay inside bounds set from their spread at fixed seeds; the
test split holds the mix's shares; and a dataset ordered the way the old mix did (each class's
quota from the front of the order) is caught by stats and verify.
"""
from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from datagen.pairs import cuts
from datagen.pairs.cuts import key_order
from datagen.pairs.options import parse_overlap_mix
from datagen.pairs.stage import pair_dataset
from datagen.pairs.stats import dataset_stats
from datagen.shards.order import ALPHA, block_test, order_report
from datagen.shards.tar import read_shard
from datagen.shards.verify import verify_dataset
from pair_support import KW, SMALL, copy_dir

ONE = dict(unit_views=10 ** 9, bucket_pairs=10 ** 9)
MIXES = ["natural", "balanced", "large=0.8,small=0.1,none=0.1", "large=1,small=1,none=0"]
# Bounds from the spread at fixed seeds: 8 seeds x 5 mixes of this fixture gave a smallest
# Bonferroni p of 0.001 (500 more seeds of two mixes: uniform p-values) and a largest |z| of 4.9; a
# sorted-by-class order gives p < 1e-100 and |z| > 15.
P_MIN = 3e-4
Z_MAX = 12.0


def _check_order(t: dict) -> dict:
    rep = order_report(t)
    for split, o in rep.items():
        assert o.n and len(o.tests) >= 6, (split, o.tests)
        assert o.p >= P_MIN, str(o)
        assert max(x.max_z for x in o.tests) <= Z_MAX, str(o)
    return rep


def _pair_problems(d) -> list[str]:
    """verify's problems with pairs.parquet (the fixture's view shards are stand-ins)."""
    return [p for p in verify_dataset(d).problems if p.startswith("pairs.parquet")]


def _shares(t: dict, split: str) -> dict:
    out = {}
    for kind in ("same", "cross"):
        m = [(s == split) and ((p1 == p2) == (kind == "same")) for s, p1, p2 in zip(t["split"], t["pano1"], t["pano2"])]
        ov = [o for o, k in zip(t["overlap"], m) if k]
        out[kind] = {c: ov.count(c) for c in ("large", "small", "none")}
    return out


@pytest.mark.parametrize("mix", MIXES)
@pytest.mark.parametrize("units", ["one", "many"])
def test_order_is_independent_of_the_labels(tmp_path, streets_dir, mix, units):
    d = copy_dir(streets_dir, tmp_path / "d")
    pair_dataset(d, workers=1, overlap_mix=mix, **(ONE if units == "one" else SMALL), **KW)
    t = pq.read_table(d / "pairs.parquet").to_pydict()
    _check_order(t)
    # the test split honours the mix as the train split does: shares per kind, to the rounding
    w = parse_overlap_mix(mix)
    assert sum(s == "test" for s in t["split"]) == KW["test_pairs"]
    for split in ("train", "test"):
        for kind, got in _shares(t, split).items():
            n = sum(got.values())
            assert n > 20, (split, kind)
            if w is not None:  # 6 seeds x 4 mixes: at most 1.4 pairs off w * n; verify allows < 5
                assert all(abs(got[c] - w[c] * n) < 3.5 for c in got), (split, kind, got)
    assert not _pair_problems(d)
    text = str(dataset_stats(d, write_png=False))
    assert "p = " in text and "ORDER DEPENDS" not in text


@pytest.mark.parametrize("mix", ["natural", "large=0.8,small=0.1,none=0.1"])
def test_shard_store_tars_are_random_draws(tmp_path, street_dir, mix):
    d = copy_dir(street_dir, tmp_path / "d")
    pair_dataset(d, workers=1, overlap_mix=mix, max_translation=10, pairs_per_pano=40, cross_pairs_per_pano=40,
                 test_pairs=100, shard_size=25, progress=False, seed=2)
    t = pq.read_table(d / "pairs.parquet").to_pydict()
    # the tars hold the rows in pairs.parquet's order, so its tests are the tars' tests
    got = [k for sh in dict.fromkeys(t["shard"]) for k, _ in read_shard(d / sh)]
    assert got == t["pair_id"] and len(set(t["shard"])) >= 8
    rep = _check_order(t)
    assert len({x.blocks for x in rep["train"].tests}) == 2  # across tars and across runs
    assert verify_dataset(d).ok


def test_selection_inside_a_stratum_is_independent_of_the_order():
    """The pairs a cut keeps are not the front of the order: the selection key decides."""
    rng = np.random.default_rng(0)
    n = 20000
    key = rng.integers(0, 2 ** 52, n, dtype=np.uint64)  # every key in stratum 0
    cls = (rng.random(n) < 0.5).astype(np.int8)
    zeros = np.zeros(n, np.int8)
    keep = np.zeros((1, 2, 2, 3), np.int64)
    keep[0, 0, 0] = [1000, int((cls == 1).sum()), 0]  # 1,000 of the ~10,000 'large', every 'small'
    kept = cuts.apply_cuts(key, zeros, zeros, cls, keep, 0, seed=5)
    assert len(kept) == 1000 + (cls == 1).sum()
    assert (np.diff(key[kept].astype(np.float64)) > 0).all()  # in order of key
    large = np.flatnonzero(cls == 0)
    rank = np.empty(len(large))
    rank[key_order(key[large])] = np.arange(len(large)) / len(large)  # place of each in the order
    chosen = np.isin(large, kept)
    z = (rank[chosen].mean() - 0.5) / np.sqrt(1 / 12 / chosen.sum())
    # 20 seeds: |z| <= 2.31; keeping the smallest order keys gives z = -49
    assert abs(z) < 5.0


def _front_filled(counts, want, weights, test_pairs, mix, notes, seed, flat=False):
    """The allocation the old mix made: each cell's quota from the front of the order."""
    counts = np.asarray(counts, np.int64)
    quota = cuts.quotas(counts.sum(axis=0), np.asarray(want, np.int64), weights, test_pairs, mix, notes, flat)
    before = np.cumsum(counts, axis=0) - counts
    return np.clip(quota[None] - before, 0, counts)


def test_stats_and_verify_flag_an_order_that_depends_on_the_labels(tmp_path, streets_dir, monkeypatch):
    d = copy_dir(streets_dir, tmp_path / "d")
    monkeypatch.setattr("datagen.pairs.cuts.plan_cuts", _front_filled)
    pair_dataset(d, workers=1, overlap_mix="large=0.8,small=0.1,none=0.1", **SMALL, **KW)
    monkeypatch.undo()
    problems = _pair_problems(d)
    assert any("train: the order of the pairs depends on their labels" in p for p in problems), problems
    text = str(dataset_stats(d, write_png=False))
    assert "ORDER DEPENDS ON THE LABELS" in text
    o = order_report(pq.read_table(d / "pairs.parquet").to_pydict())["train"]
    assert o.p < ALPHA and o.worst().label in ("overlap", "angle")
    # the same pairing in a random order passes: test_order_is_independent_of_the_labels[many-large=0.8,...]


def test_verify_checks_the_recorded_mix_shares(tmp_path, streets_dir):
    d = copy_dir(streets_dir, tmp_path / "d")
    pair_dataset(d, workers=1, overlap_mix="balanced", **KW)
    import json
    doc = json.loads((d / "dataset.json").read_text())
    doc["pair"]["mix_weights"] = {"large": 0.8, "small": 0.1, "none": 0.1}
    (d / "dataset.json").write_text(json.dumps(doc))
    problems = _pair_problems(d)
    assert len(problems) == 4 and all("the recorded overlap mix asks" in p for p in problems), problems


def test_block_test_on_known_tables():
    # a sorted order: every block pure
    codes = np.repeat([0, 1, 2], 100)
    t = block_test(codes, np.arange(300) // 30, "x", "runs")
    assert t.p < 1e-50 and t.df == 18
    # chi-square by hand for a 2 x 2 table: [[30, 20], [20, 30]] -> 4.0
    codes = np.r_[np.zeros(30), np.ones(20), np.zeros(20), np.ones(30)]
    t = block_test(codes, np.r_[np.zeros(50), np.ones(50)], "x", "runs")
    assert t.chi2 == pytest.approx(4.0) and t.df == 1 and t.p == pytest.approx(0.0455, abs=1e-4)
    # one category: nothing to test
    assert block_test(np.zeros(100), np.arange(100) // 10, "x", "runs") is None
