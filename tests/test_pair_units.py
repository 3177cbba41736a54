"""The pair units' internals: ids as numbers, gathers in numpy's layout, sort order, streaming.

What each trick must keep is the bytes of the output: the stage writes the same pairs.parquet
however the units window their labels and however the shuffle reads its bucket.
"""
from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from datagen import geometry as geo
from datagen.pairs import ids as I
from datagen.pairs import units as U
from datagen.pairs.keys import key_order
from datagen.pairs.labels import matrices, overlap_codes, scene_ids
from datagen.pairs.select import pair_params, unit_candidates
from datagen.pairs.stage import pair_dataset
from test_pair_scale import KW, _copy, streets_dir, street_views  # noqa: F401  (fixture)


# --- ids from Arrow and from numpy: the same numbers, so the same pairs ---

def _views_table(seed: int = 0) -> tuple[dict, pa.Table]:
    v = street_views(60, 5, n_streets=3, seed=seed)
    n = len(v["view_id"])
    rng = np.random.default_rng(seed)
    scene = v["scene_id"][::5].astype(object)  # one a panorama
    scene[rng.random(len(scene)) < 0.2] = None  # no scene: the pano_id stands in
    scene[np.arange(len(scene)) % 7 == 3] = ""   # empty is missing too
    scene[np.arange(len(scene)) % 11 == 4] = "p00001"  # a scene named like a panorama
    v = dict(v, scene_id=np.repeat(scene, 5))
    perm = rng.permutation(n)  # rows in no order: view order comes from view_id
    v = {k: np.asarray(x)[perm] for k, x in v.items()}
    table = pa.table({k: pa.array(list(x) if x.dtype == object else x) for k, x in v.items()})
    numpy_views = {k: (np.array(["" if s is None else s for s in x]) if x.dtype == object else x)
                   for k, x in v.items()}
    return numpy_views, table


def test_ids_from_arrow_match_ids_from_numpy():
    views, table = _views_table()
    a, b = I.from_arrow(table), I.from_numpy(views)
    assert np.array_equal(a.pano_key, b.pano_key)
    for name in ("pano_code", "view_rank", "scene"):
        assert np.array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name))), name
    assert a.scenes.tolist() == b.scenes.tolist()
    # the labels' scene: the stored scene_id, or the pano_id where it is missing
    assert a.scenes[a.label_scene].tolist() == scene_ids(views).tolist()
    # order of view ids: what np.lexsort on the strings gives (an independent oracle)
    order = np.lexsort((views["view_id"], views["pano_id"]))
    assert np.array_equal(np.lexsort((a.view_rank, a.pano_code)), order)


def test_ids_compare_as_numpy_strings_do():
    """numpy str drops trailing NULs: "p1\\0" is "p1" there, so it must be one panorama here too."""
    t = pa.table({"view_id": ["a-1", "a-0\x00", "b-0", "a-0", "c-0"], "pano_id": ["a", "a\x00", "b", "a", "c"],
                  "scene_id": ["s", "s", None, "s", "\x00"]})
    ids = I.from_arrow(t)
    assert ids.pano_code[0] == ids.pano_code[1] == ids.pano_code[3] != ids.pano_code[2]
    assert ids.duplicates  # "a-0\0" and "a-0" are one id for numpy: refused as before
    # a scene of NULs alone: missing for selection (numpy sees ""), written as numpy str gives it ("")
    assert ids.scenes[ids.scene].tolist() == ["s", "s", "b", "s", "c"]
    assert ids.scenes[ids.label_scene].tolist() == ["s", "s", "b", "s", ""]


def test_unit_candidates_are_the_same_from_either_ids():
    views, table = _views_table(1)
    params = pair_params(max_translation=10.0, pairs_per_pano=4, cross_pairs_per_pano=6, seed=5)
    core = np.ones(len(views["view_id"]), bool)
    a = unit_candidates(views, core, params, ("rank", 2 ** 62), I.from_arrow(table))
    b = unit_candidates(views, core, params, ("rank", 2 ** 62))
    for name in ("view1", "view2", "key", "split", "kind", "cls"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.test_scenes == b.test_scenes and a.stats == b.stats and len(a.key) > 200


# --- numeric shortcuts that must give the very same bits ---

def test_matrices_gathers_in_the_layout_fancy_indexing_gives():
    rng = np.random.default_rng(0)
    rv = geo.world_to_camera(rng.uniform(-180, 180, 500), rng.uniform(-40, 40, 500), rng.uniform(-5, 5, 500))
    rows = rng.integers(0, 250, 2000).astype(np.int32)
    for m in (rv, np.ascontiguousarray(rv), rv[::2], np.asfortranarray(rv)):
        want, got = m[rows], matrices(m, rows)
        assert got.strides == want.strides and np.array_equal(got, want)
        # matmul hands BLAS transposed operands as such: the layout is part of the result's bits
        r2 = m[(rows + 1) % len(m)]
        assert np.array_equal(geo.relative_rotation(want, r2).view(np.uint64),
                              geo.relative_rotation(got, r2).view(np.uint64))


def test_overlap_codes_match_the_class_names():
    a = np.r_[np.linspace(-1, 200, 5001), 45.0, 90.0, np.nextafter(45.0, 0), np.nextafter(90.0, 200), np.nan]
    names = np.asarray(geo.overlap_class(a)).reshape(-1)
    assert [geo.OVERLAP_CLASSES[k] for k in overlap_codes(a)] == names.tolist()


def test_key_order_is_the_stable_order():
    rng = np.random.default_rng(0)
    for key in (rng.integers(0, 2 ** 63, 5000, dtype=np.uint64), rng.integers(0, 50, 5000).astype(np.uint64),
                np.zeros(0, np.uint64), np.array([3, 1, 3, 1], np.uint64)):
        assert np.array_equal(key_order(key), np.argsort(key, kind="stable"))


# --- streaming: windows, fine ranges and the test pass never change the bytes ---

def test_windows_and_fine_ranges_never_change_the_bytes(tmp_path, streets_dir, monkeypatch):
    kw = dict(KW, unit_views=400, bucket_pairs=3000)
    base = _copy(streets_dir, tmp_path / "base")
    pair_dataset(base, workers=1, **kw)
    want = (base / "pairs.parquet").read_bytes()
    for label_rows, fine_bits in ((7, 0), (1000, 5)):
        monkeypatch.setattr(U, "LABEL_ROWS", label_rows)
        monkeypatch.setattr(U, "FINE_BITS", fine_bits)
        d = _copy(streets_dir, tmp_path / f"w{label_rows}")
        pair_dataset(d, workers=1, **kw)
        assert (d / "pairs.parquet").read_bytes() == want, (label_rows, fine_bits)


def test_many_test_pairs_take_a_second_pass_with_the_same_rows(tmp_path, streets_dir, monkeypatch):
    """Test rows beyond a fine range's worth are read again after the train rows, not held."""
    kw = dict(KW, unit_views=400, bucket_pairs=3000, test_pairs=10 ** 9, test_scenes="s1,s2")
    a = _copy(streets_dir, tmp_path / "a")
    pair_dataset(a, workers=1, **kw)
    monkeypatch.setattr(U, "HOLD_ROWS", 0)
    passes = []
    real = U._fine_rows
    monkeypatch.setattr(U, "_fine_rows", lambda *x: passes.append(x[2]) or real(*x))
    b = _copy(streets_dir, tmp_path / "b")
    pair_dataset(b, workers=1, **kw)
    assert len(passes) > len(set(passes))  # some fine range was read twice
    assert (a / "pairs.parquet").read_bytes() == (b / "pairs.parquet").read_bytes()
    t = pq.read_table(a / "pairs.parquet")
    assert set(t.column("split").to_pylist()) == {"train", "test"} and t.num_rows > 5000


def test_run_batches_are_run_batch_rows():
    runs, t = U.Runs(), pa.table({"x": np.arange(10_000)})
    out = [b for i in range(0, 10_000, 777) for b in runs.add(t.slice(i, 777))] + list(runs.flush())
    assert [b.num_rows for b in out] == [U.RUN_BATCH] * 2 + [10_000 - 2 * U.RUN_BATCH]
    assert pa.Table.from_batches(out).column("x").to_pylist() == list(range(10_000))


def _draw_rounds_oracle(need, draw, rounds):
    """The draw rounds as first written: lexsort by (group, counter), np.unique for first pairs."""
    G = len(need)
    nxt = np.zeros(G, np.int64)
    g = ctr = a = b = np.zeros(0, np.int64)
    for _ in range(rounds):
        short = need - np.bincount(g, minlength=G)
        if not (short > 0).any():
            break
        extra = np.where(short > 0, np.ceil(short * 1.3).astype(np.int64) + 2, 0)
        gn = np.repeat(np.arange(G), extra)
        cn = np.repeat(nxt, extra) + (np.arange(len(gn)) - np.repeat(np.cumsum(extra) - extra, extra))
        nxt += extra
        an, bn = draw(gn, cn)
        g, ctr, a, b = (np.r_[x, y] for x, y in ((g, gn), (ctr, cn), (a, an), (b, bn)))
        o = np.lexsort((ctr, g))
        g, ctr, a, b = g[o], ctr[o], a[o], b[o]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        _, first = np.unique(lo * (int(hi.max()) + 1) + hi, return_index=True)
        keep = np.sort(first)
        g, ctr, a, b = g[keep], ctr[keep], a[keep], b[keep]
        starts = np.r_[0, np.flatnonzero(g[1:] != g[:-1]) + 1] if len(g) else np.zeros(0, np.int64)
        rank = np.arange(len(g)) - np.repeat(starts, np.diff(np.r_[starts, len(g)]))
        keep = rank < need[g]
        g, ctr, a, b = g[keep], ctr[keep], a[keep], b[keep]
    return g, ctr, a, b


def test_draw_rounds_match_the_first_version():
    from datagen.pairs import draw as D
    rng = np.random.default_rng(0)
    for trial in range(40):
        G, k = int(rng.integers(1, 300)), int(rng.integers(2, 7))  # k views: few distinct pairs, many repeats
        need = rng.integers(0, k * (k - 1) // 2 + 3, G)
        salt = int(rng.integers(1, 1000))

        def draw(g, ctr):
            h = (np.asarray(g, np.int64) * 7919 + np.asarray(ctr, np.int64) * 104729 + salt) % 1000003
            return g * 10 + h % k, g * 10 + (h // k) % k

        for rounds in (1, 3, 12):
            for x, y in zip(_draw_rounds_oracle(need, draw, rounds), D._draw_rounds(need, draw, rounds)):
                assert np.array_equal(x, y), (trial, rounds)


def test_unit_environment_is_scoped_and_yields_to_the_user(monkeypatch):
    import os
    from datagen.pairs.work import unit_environment
    monkeypatch.delenv("MALLOC_ARENA_MAX", raising=False)
    monkeypatch.setenv("ARROW_DEFAULT_MEMORY_POOL", "jemalloc")
    with unit_environment():
        assert os.environ["MALLOC_ARENA_MAX"] == "2" and os.environ["ARROW_DEFAULT_MEMORY_POOL"] == "jemalloc"
    assert "MALLOC_ARENA_MAX" not in os.environ and os.environ["ARROW_DEFAULT_MEMORY_POOL"] == "jemalloc"
