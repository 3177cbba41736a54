"""The pair units' internals: ids as numbers, gathers in numpy's layout, sort order, streaming.

What each trick must keep is the bytes of the output: the stage writes the same pairs.parquet
however the units window their labels and however the shuffle reads its bucket.
"""
from __future__ import annotations

import hashlib

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from datagen import geometry as geo
from datagen.pairs import units, work
from datagen.pairs.candidates import _draw_rounds, view_ids
from datagen.pairs.cuts import key_order
from datagen.pairs.labels import angle_classes, matrices
from datagen.pairs.stage import pair_dataset
from pair_support import KW, copy_dir, parquet_bytes, street_views


# --- ids as numbers: what selection compares, against plain Python on the strings ---

def _views_table(seed: int = 0) -> pa.Table:
    v = street_views(60, 5, n_streets=3, seed=seed)
    rng = np.random.default_rng(seed)
    scene = v["scene_id"][::5].astype(object)  # one a panorama
    scene[rng.random(len(scene)) < 0.2] = None  # no scene: the pano_id stands in
    scene[np.arange(len(scene)) % 7 == 3] = ""   # empty is missing too
    scene[np.arange(len(scene)) % 11 == 4] = "p00001"  # a scene named like a panorama
    v = dict(v, scene_id=np.repeat(scene, 5))
    perm = rng.permutation(len(v["view_id"]))  # rows in no order: view order comes from view_id
    return pa.table({k: pa.array(list(np.asarray(x)[perm]) if np.asarray(x).dtype.kind in "OU" else np.asarray(x)[perm])
                     for k, x in v.items()})


def test_view_ids_are_the_strings_as_numbers():
    t = _views_table()
    ids = view_ids(t)
    view, pano, scene = (t.column(c).to_pylist() for c in ("view_id", "pano_id", "scene_id"))
    n = len(view)
    same_pano = np.equal.outer(np.array(pano, object), np.array(pano, object))
    assert np.array_equal(np.equal.outer(ids.pano_code, ids.pano_code), same_pano)
    blake = [int.from_bytes(hashlib.blake2b(p.encode(), digest_size=8).digest(), "little") for p in pano]
    assert ids.pano_key.tolist() == blake
    # view order: Python's order of the strings (code points), dense ranks 0..n-1
    assert np.argsort(ids.view_rank).tolist() == sorted(range(n), key=lambda i: view[i]) and not ids.duplicates
    # a view's scene: its scene_id, or its pano_id where that is None or empty
    want = [p if s in (None, "") else s for s, p in zip(scene, pano)]
    assert ids.scenes.take(pa.array(ids.scene)).to_pylist() == want


def test_ids_are_compared_exactly():
    """No string is equal to another it is not: "a\0" is not "a" (numpy's str would drop the NUL)."""
    t = pa.table({"view_id": ["a-1", "a-0\x00", "b-0", "a-0", "c-0"], "pano_id": ["a", "a\x00", "b", "a", "c"],
                  "scene_id": ["s", "s", None, "s", "\x00"]})
    ids = view_ids(t)
    assert ids.pano_code[0] == ids.pano_code[3] != ids.pano_code[1] and ids.pano_code[2] != ids.pano_code[0]
    assert not ids.duplicates  # "a-0\0" and "a-0" are two ids
    assert ids.scenes.take(pa.array(ids.scene)).to_pylist() == ["s", "s", "b", "s", "\x00"]
    dup = view_ids(pa.table({"view_id": ["x", "y", "x"], "pano_id": ["p", "p", "p"]}))
    assert dup.duplicates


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


def test_angle_classes_match_the_class_names():
    a = np.r_[np.linspace(-1, 200, 5001), 45.0, 90.0, np.nextafter(45.0, 0), np.nextafter(90.0, 200), np.nan]
    names = np.asarray(geo.overlap_class(a)).reshape(-1)
    assert [geo.OVERLAP_CLASSES[k] for k in angle_classes(a)] == names.tolist()


def test_key_order_is_the_stable_order():
    rng = np.random.default_rng(0)
    for key in (rng.integers(0, 2 ** 63, 5000, dtype=np.uint64), rng.integers(0, 50, 5000).astype(np.uint64),
                np.zeros(0, np.uint64), np.array([3, 1, 3, 1], np.uint64)):
        assert np.array_equal(key_order(key), np.argsort(key, kind="stable"))


# --- streaming: windows, fine ranges and the test pass never change the bytes ---

def test_windows_and_fine_ranges_never_change_the_bytes(tmp_path, streets_dir, monkeypatch):
    kw = dict(KW, unit_views=400, bucket_pairs=3000)
    base = copy_dir(streets_dir, tmp_path / "base")
    pair_dataset(base, workers=1, **kw)
    want = parquet_bytes(base)
    for label_rows, fine_bits in ((7, 0), (1000, 5)):
        monkeypatch.setattr(units, "LABEL_ROWS", label_rows)
        monkeypatch.setattr(units, "FINE_BITS", fine_bits)
        d = copy_dir(streets_dir, tmp_path / f"w{label_rows}")
        pair_dataset(d, workers=1, **kw)
        assert parquet_bytes(d) == want, (label_rows, fine_bits)


def test_many_test_pairs_take_a_second_pass_with_the_same_rows(tmp_path, streets_dir, monkeypatch):
    """Test rows beyond a fine range's worth are read again after the train rows, not held."""
    kw = dict(KW, unit_views=400, bucket_pairs=3000, test_pairs=10 ** 9, test_scenes="s1,s2")
    a = copy_dir(streets_dir, tmp_path / "a")
    pair_dataset(a, workers=1, **kw)
    monkeypatch.setattr(units, "HOLD_ROWS", 0)
    passes = []
    real = units._fine_rows
    monkeypatch.setattr(units, "_fine_rows", lambda *x: passes.append(x[2]) or real(*x))
    b = copy_dir(streets_dir, tmp_path / "b")
    pair_dataset(b, workers=1, **kw)
    assert len(passes) > len(set(passes))  # some fine range was read twice
    assert parquet_bytes(a) == parquet_bytes(b)
    t = pq.read_table(a / "pairs.parquet")
    assert set(t.column("split").to_pylist()) == {"train", "test"} and t.num_rows > 5000


def test_run_batches_are_run_batch_rows():
    runs, t = work.Runs(), pa.table({"x": np.arange(10_000)})
    out = [b for i in range(0, 10_000, 777) for b in runs.add(t.slice(i, 777))] + list(runs.flush())
    assert [b.num_rows for b in out] == [work.RUN_BATCH] * 2 + [10_000 - 2 * work.RUN_BATCH]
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
    rng = np.random.default_rng(0)
    for trial in range(40):
        G, k = int(rng.integers(1, 300)), int(rng.integers(2, 7))  # k views: few distinct pairs, many repeats
        need = rng.integers(0, k * (k - 1) // 2 + 3, G)
        salt = int(rng.integers(1, 1000))

        def draw(g, ctr):
            h = (np.asarray(g, np.int64) * 7919 + np.asarray(ctr, np.int64) * 104729 + salt) % 1000003
            return g * 10 + h % k, g * 10 + (h // k) % k

        for rounds in (1, 3, 12):
            for x, y in zip(_draw_rounds_oracle(need, draw, rounds), _draw_rounds(need, draw, rounds)):
                assert np.array_equal(x, y), (trial, rounds)


def test_unit_environment_is_scoped_and_yields_to_the_user(monkeypatch):
    import os
    from datagen.pairs.work import unit_environment
    monkeypatch.delenv("MALLOC_ARENA_MAX", raising=False)
    monkeypatch.setenv("ARROW_DEFAULT_MEMORY_POOL", "jemalloc")
    with unit_environment():
        assert os.environ["MALLOC_ARENA_MAX"] == "2" and os.environ["ARROW_DEFAULT_MEMORY_POOL"] == "jemalloc"
    assert "MALLOC_ARENA_MAX" not in os.environ and os.environ["ARROW_DEFAULT_MEMORY_POOL"] == "jemalloc"
