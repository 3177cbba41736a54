"""--overlap-mix angle:W: a flat histogram of the geodesic angle over W-degree bins, exact counts, random order.

The candidates of an angle mix are the natural mix's at 6x the pair counts (the candidate factor
multiplies the same draws), so a natural run at 6x with every test pair kept gives every
candidate's angle. Against those, per split and kind: every bin keeps exactly the same number L of
pairs where it has L candidates, and all of its candidates where it has fewer (the shortfall goes
to the others); the order passes issue 12's tests (test_pair_order's bounds); the bytes do not
depend on the workers or the units.
"""
from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from datagen import DatagenError
from datagen.pairs.options import CANDIDATE_FACTOR
from datagen.pairs.stage import pair_dataset
from datagen.shards.order import order_report
from pair_support import KW, SMALL, copy_dir

P_MIN, Z_MAX = 3e-4, 12.0  # test_pair_order's bounds


def _hist(t: dict, split: str, same: bool, width: int) -> np.ndarray:
    a = np.array([x for x, s, p1, p2 in zip(t["angle_deg"], t["split"], t["pano1"], t["pano2"])
                  if s == split and (p1 == p2) == same])
    return np.bincount(np.minimum((a // width).astype(int), 180 // width - 1), minlength=180 // width)


@pytest.fixture(scope="module")
def candidates(streets_dir, tmp_path_factory):
    d = copy_dir(streets_dir, tmp_path_factory.mktemp("cands") / "d")
    f = CANDIDATE_FACTOR
    pair_dataset(d, workers=1, **dict(KW, pairs_per_pano=KW["pairs_per_pano"] * f,
                                      cross_pairs_per_pano=KW["cross_pairs_per_pano"] * f, test_pairs=10 ** 9))
    return pq.read_table(d / "pairs.parquet").to_pydict()


@pytest.mark.parametrize("width", [10, 1, 60])  # 60: three bins, as many as the overlap classes
def test_histogram_is_flat_where_candidates_allow(tmp_path, streets_dir, candidates, width):
    d = copy_dir(streets_dir, tmp_path / "d")
    s = pair_dataset(d, workers=1, overlap_mix=f"angle:{width}", **dict(KW, test_pairs=600))
    t = pq.read_table(d / "pairs.parquet").to_pydict()
    levels, f = {}, CANDIDATE_FACTOR
    for split in ("train", "test"):
        for same in (True, False):
            got, avail = _hist(t, split, same, width), _hist(candidates, split, same, width)
            level = got.max()
            assert level > 0 and (got <= avail).all()
            # every bin: exactly the level, or all its candidates when it has fewer
            assert ((got == level) | (got == avail)).all() and (got[avail >= level] == level).all(), (split, same)
            levels[split, same] = (int(level), int((avail < level).sum()))
            if split == "train":  # the pairs asked: pairs_per_pano a panorama; the cross candidates / 6
                asked = (KW["pairs_per_pano"] * len({p for p, x in zip(candidates["pano1"], candidates["split"])
                                                     if x == "train"}) if same else int(avail.sum()) // f)
                # the largest level within what was asked: the short bins' shortfall went to the others
                assert got.sum() <= asked < np.minimum(avail, level + 1).sum(), (same, got.sum(), asked)
    assert 300 <= sum(x == "test" for x in t["split"]) <= 600
    if width == 10:  # the fixture's candidates: some 10-degree bins short, most not
        assert levels["train", True][0] >= 10 and levels["train", False][0] >= 10, levels
    # a short bin is always said; a note without one says the remainder (under one a bin) was left out
    said = [n for n in s.notes if "angle:" in n]
    assert bool(said) >= any(n for _, n in levels.values()), s.notes
    assert all("give all they have" in n or "left out" in n for n in said), said
    # the overlap class is still the angle rule's, and dataset.json counts it
    assert all(o == ("large" if a < 45 else "small" if a <= 90 else "none") for o, a in zip(t["overlap"], t["angle_deg"]))
    assert sum(sum(k.values()) for v in s.counts.values() for k in v.values()) == len(t["pair_id"])
    for split, o in order_report(t).items():
        assert o.n and len(o.tests) >= 6 and o.p >= P_MIN and max(x.max_z for x in o.tests) <= Z_MAX, str(o)


def test_bytes_do_not_depend_on_workers_or_units(tmp_path, streets_dir):
    import json
    docs = []
    for name, kw in (("a", dict(workers=1, unit_views=10 ** 9, bucket_pairs=10 ** 9)), ("b", dict(workers=2, **SMALL))):
        d = copy_dir(streets_dir, tmp_path / name)
        pair_dataset(d, overlap_mix="angle:10", **kw, **KW)
        docs.append(json.loads((d / "dataset.json").read_text())["pair"]["pairs_parquet"]["sha256"])
    assert docs[0] == docs[1]


@pytest.mark.parametrize("mix", ["angle:7", "angle:0", "angle:x", "angle:360"])
def test_bad_widths_are_one_line(tmp_path, mix):
    with pytest.raises(DatagenError, match=r"angle:W takes a bin width W in whole degrees that divides 180"):
        pair_dataset(tmp_path / "nothing", workers=1, progress=False, overlap_mix=mix)
