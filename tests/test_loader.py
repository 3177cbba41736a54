"""The streaming loader: exactly-once across ranks x workers, per-epoch order, resume, corrupt shards."""
from __future__ import annotations

import collections
import functools
import http.server
import json
import re
import shutil
import sys
import threading
import warnings
import zlib

import cv2
import numpy as np
import pyarrow as pa
import pytest
import torch

from datagen import DatagenError
from datagen.runtime import seeding
from datagen.loader import PairLoader, decode, plan, slots, sources, stages
from datagen.shards.manifest import write_table
from datagen.shards.tar import read_shard, tar_samples, write_shard
from datagen.sources.panorama import jpeg_size

SIZES = (7, 13, 4, 9, 11)  # ragged on purpose: 44 samples
N = sum(SIZES)


def _jpeg(bgr: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


def _sample(pid: str, i: int, bgr1=None):
    rng = np.random.default_rng(i)
    img1 = bgr1 if bgr1 is not None else rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    img2 = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    rot = np.eye(3) if i % 2 else np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)
    jpg1, jpg2 = _jpeg(img1), _jpeg(img2)
    meta = {"pair_id": pid, "rel_yaw_bin": i % 360, "pitch1_bin": (i * 7) % 360, "pitch2_bin": (i * 11) % 360,
            "rotation": rot.ravel().tolist(), "overlap": ("large", "small", "none")[i % 3], "split": "train",
            "view1_crc32": zlib.crc32(jpg1), "view2_crc32": zlib.crc32(jpg2)}
    return pid, {"img1.jpg": jpg1, "img2.jpg": jpg2, "json": json.dumps(meta).encode()}


def make_data(root, sizes=SIZES, red_first=False):
    """DIR/pairs/train-00000k.tar with ragged sizes, and DIR/pairs.parquet naming them."""
    rows, i = [], 0
    for k, n in enumerate(sizes):
        samples = []
        for j in range(n):
            red = np.zeros((64, 64, 3), np.uint8)
            red[..., 2] = 255  # BGR: pure red
            samples.append(_sample(f"p{i:04d}", i, red if red_first and i == 0 else None))
            rows.append({"pair_id": f"p{i:04d}", "split": "train", "shard": f"pairs/train-{k:06d}.tar", "index": j})
            i += 1
        write_shard(root / "pairs" / f"train-{k:06d}.tar", samples)
    (root / "pairs.parquet").mkdir(parents=True, exist_ok=True)  # a folder of parts (manifests/pairs.md)
    write_table(root / "pairs.parquet" / "part-00000.parquet", pa.Table.from_pylist(rows), kind="pairs")
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_data(tmp_path_factory.mktemp("pairs"))


def ids(loader):
    return [b["pair_id"] for b in loader]


def flat(batches):
    return [p for b in batches for p in b]


ALL = {f"p{i:04d}" for i in range(N)}


@pytest.mark.parametrize("ragged", ["drop", "pad"])
def test_two_ranks_two_workers_exactly_once(data, ragged):
    ranks = [PairLoader(data, batch_size=4, image_size=32, shuffle_buffer=8, seed=3, num_workers=2,
                        rank=r, world_size=2, ragged=ragged) for r in (0, 1)]
    assert len(ranks[0]) == len(ranks[1]) == (N // 8 if ragged == "drop" else -(-N // 8))
    for epoch in range(2):
        got = []
        for ld in ranks:
            ld.set_epoch(epoch)
            batches = ids(ld)
            assert len(batches) == len(ld)  # same count on both ranks
            assert all(len(b) == 4 for b in batches)
            got += flat(batches)
        count = collections.Counter(got)
        if ragged == "drop":
            assert max(count.values()) == 1
            assert len(ALL - set(count)) == ranks[0].dropped_per_epoch == N % 8
        else:
            assert set(count) == ALL
            assert sum(count.values()) - N == sum(ld.padded_per_epoch for ld in ranks) == -N % 8
    drops = [ld.stats["dropped_samples"] for ld in ranks]
    pads = sum(ld.stats["padded_samples"] for ld in ranks)
    assert (drops, pads) == (([2 * (N % 8)] * 2, 0) if ragged == "drop" else ([0, 0], 2 * (-N % 8)))


def test_sources_agree(data, tmp_path):
    kw = dict(batch_size=4, image_size=32, num_workers=0, ragged="pad", world_size=1)
    folder = set(flat(ids(PairLoader(data, **kw))))
    brace = set(flat(ids(PairLoader(str(data / "pairs" / "train-{000000..000004}.tar"), **kw))))
    listed = set(flat(ids(PairLoader(sorted((data / "pairs").glob("*.tar")), **kw))))
    counted = set(flat(ids(PairLoader({str(data / "pairs" / f"train-{k:06d}.tar"): n for k, n in enumerate(SIZES)}, **kw))))
    assert folder == brace == listed == counted == ALL
    with pytest.raises(DatagenError, match="no pairs in split 'test'"):
        PairLoader(data, split="test")
    with pytest.raises(DatagenError, match="not a data folder"):
        PairLoader(tmp_path / "missing")
    with pytest.raises(DatagenError, match="ragged"):
        PairLoader(data, ragged="wrap")
    with pytest.raises(DatagenError, match="fewer than"):
        PairLoader(data, batch_size=40, world_size=2, rank=0)


def test_fsspec_and_http_sources(data, monkeypatch):
    import fsspec

    fs = fsspec.filesystem("memory")
    for p in [*sorted((data / "pairs.parquet").glob("part-*.parquet")), *sorted((data / "pairs").glob("*.tar"))]:
        fs.pipe(f"/ds/{p.relative_to(data)}", p.read_bytes())
    kw = dict(batch_size=4, image_size=32, num_workers=0, ragged="pad", world_size=1, shuffle=False)
    assert set(flat(ids(PairLoader("memory://ds", **kw)))) == ALL

    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(data))
    handler.log_message = lambda *a, **k: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    monkeypatch.setitem(sys.modules, "fsspec", None)  # http(s) needs no fsspec (not in the base install)
    try:
        base = f"http://127.0.0.1:{server.server_address[1]}"
        assert set(flat(ids(PairLoader(f"{base}/pairs/train-{{000000..000004}}.tar", **kw)))) == ALL
        assert set(flat(ids(PairLoader(base, **kw)))) == ALL  # a folder: its pairs.parquet over http
    finally:
        server.shutdown()


@pytest.mark.filterwarnings("ignore:This DataLoader will create")
def test_epoch_order_reshuffles_and_is_reproducible(data):
    kw = dict(batch_size=4, image_size=32, shuffle_buffer=8, seed=5, num_workers=2, world_size=1)
    a = PairLoader(data, **kw)
    e0, e1 = flat(ids(a)), flat(ids(a))  # the second pass is epoch 1 (auto-advance)
    assert e0 != e1 and set(e0) == set(e1)
    assert plan.shard_order(5, 5, 0, True) != plan.shard_order(5, 5, 1, True)  # shard order too, not only the buffer
    b = PairLoader(data, **kw)
    b.set_epoch(1)
    assert flat(ids(b)) == e1
    other_seed = PairLoader(data, **{**kw, "seed": 6})
    assert flat(ids(other_seed)) != e0
    sets = [set(flat(ids(PairLoader(data, **{**kw, "num_workers": w})))) for w in (0, 1, 3)]
    assert sets[0] == sets[1] == sets[2] == set(e0)


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_mid_epoch_reproduces_sequence(data, workers, monkeypatch):
    kw = dict(batch_size=4, image_size=32, shuffle_buffer=8, seed=1, num_workers=workers,
              rank=1, world_size=2, ragged="pad")
    full = PairLoader(data, **kw)
    ref0 = list(full)
    ref1 = ids(full)
    first = PairLoader(data, **kw)
    it = iter(first)
    head = [next(it) for _ in range(3)]  # odd: the two workers consumed 2 and 1
    state = first.state_dict()
    it.close()
    if workers == 0:  # consumed samples are skipped without decoding
        calls = []
        real = decode.decode_pair
        monkeypatch.setattr(decode, "decode_pair", lambda *a: calls.append(a[0]) or real(*a))
    resumed = PairLoader(data, **kw)
    resumed.load_state_dict(state)
    resumed.set_epoch(0)  # a trainer's usual call: keeps the resumed place
    tail = list(resumed)
    if workers == 0:
        assert len(calls) == (len(ref0) - 3) * 4
    got = head + tail
    assert [b["pair_id"] for b in got] == [b["pair_id"] for b in ref0]
    for a, b in zip(got, ref0):
        assert torch.equal(a["img1"], b["img1"]) and torch.equal(a["rotation"], b["rotation"])
    assert ids(resumed) == ref1  # and the next epoch continues as uninterrupted
    at_end = PairLoader(data, **kw)  # a state saved right after an epoch's last batch
    at_end.load_state_dict({**state, "batches": len(ref0)})
    at_end.set_epoch(0)
    assert ids(at_end) == [] and at_end.epoch == 1
    at_end.set_epoch(1)  # what a trainer does next: a no-op, epoch 1 is not replayed twice
    assert ids(at_end) == ref1 and at_end.epoch == 2
    with pytest.raises(DatagenError, match="num_workers"):
        PairLoader(data, **{**kw, "num_workers": workers + 3}).load_state_dict(state)


@pytest.mark.parametrize("source", ["folder", "list"])
def test_truncated_shard_skipped_and_counted(data, tmp_path, source):
    root = tmp_path / "d"
    shutil.copytree(data, root)
    bad = root / "pairs" / "train-000001.tar"  # the 13-sample shard
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    src = root if source == "folder" else sorted((root / "pairs").glob("*.tar"))
    with pytest.warns(RuntimeWarning, match="train-000001.tar: corrupt shard"):
        ranks = [PairLoader(src, batch_size=4, image_size=32, shuffle_buffer=8, num_workers=2,
                            rank=r, world_size=2) for r in (0, 1)]
        batches = [ids(ld) for ld in ranks]
    assert len(batches[0]) == len(batches[1]) == len(ranks[0]) > 0
    got = collections.Counter(flat(batches[0] + batches[1]))
    lost = {f"p{i:04d}" for i in range(7, 20)}
    # both ranks' plans hold a part of the cut shard: each meets it once (measured: 1 and 1)
    assert [ld.stats["corrupt_shards"] for ld in ranks] == [1, 1]
    skipped = sum(ld.stats["skipped_samples"] for ld in ranks)
    assert not (set(got) - ALL)
    if source == "list":  # found by the scan: the shard is left out of the plan
        assert ranks[0].num_samples == N - 13 and not set(got) & lost
    else:  # found while reading: the samples read before the cut are kept, the rest repeated
        whole = whole_samples_before_the_cut(bad.read_bytes())
        assert len(whole) == 6  # half the bytes of 13 samples
        assert lost & set(got) == whole and skipped == 13 - len(whole)
        assert sum(got.values()) - len(got) == sum(ld.stats["padded_samples"] for ld in ranks)


def whole_samples_before_the_cut(data: bytes) -> set[str]:
    """The oracle, by Python's tarfile: the keys all of whose members (img1, img2, json) end
    before the truncation."""
    import io
    import tarfile
    members = collections.defaultdict(set)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:") as tf:
        try:
            for m in tf:
                if m.offset_data + m.size <= len(data):
                    members[m.name.split(".", 1)[0]].add(m.name.split(".", 1)[1])
        except tarfile.ReadError:
            pass
    return {k for k, v in members.items() if v == {"img1.jpg", "img2.jpg", "json"}}


def test_tensors_rgb_and_normalisation(tmp_path):
    root = make_data(tmp_path, sizes=(3,), red_first=True)
    ld = PairLoader(root, batch_size=3, image_size=32, shuffle=False, num_workers=0, world_size=1)
    (b,) = list(ld)
    assert b["img1"].shape == b["img2"].shape == (3, 3, 32, 32)
    assert b["img1"].dtype == torch.float32
    for k in ("rel_yaw_bin", "pitch1_bin", "pitch2_bin", "overlap"):
        assert b[k].dtype == torch.int64 and b[k].shape == (3,)
    assert b["rotation"].dtype == torch.float32 and b["rotation"].shape == (3, 3, 3)
    assert b["pair_id"] == ["p0000", "p0001", "p0002"]
    assert b["overlap"].tolist() == [0, 1, 2] and b["rel_yaw_bin"].tolist() == [0, 1, 2]
    assert b["pitch2_bin"].tolist() == [0, 11, 22]
    assert torch.equal(b["rotation"][1], torch.eye(3))
    red = b["img1"][0].mean(dim=(1, 2))  # pure red, resized 64 -> 32
    expect = (torch.tensor([1.0, 0.0, 0.0]) - torch.tensor([0.485, 0.456, 0.406])) / torch.tensor([0.229, 0.224, 0.225])
    assert torch.allclose(red, expect, atol=0.05), red
    x = np.random.default_rng(0).integers(0, 256, (2, 3, 5, 7), dtype=np.uint8)
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    assert np.allclose(slots.normalise(x), (x / 255 - mean[:, None, None]) / std[:, None, None], atol=1e-5)
    raw = list(PairLoader(root, batch_size=3, image_size=16, shuffle=False, num_workers=0, world_size=1,
                          normalize=False))[0]
    assert raw["img1"].shape == (3, 3, 16, 16)
    assert 0.95 < raw["img1"][0, 0].mean() <= 1.0 and raw["img1"][0, 1:].max() < 0.05


def test_rank_from_environment(data, monkeypatch):
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "3")
    ld = PairLoader(data, batch_size=4, num_workers=0)
    assert (ld.rank, ld.world_size, len(ld)) == (1, 3, N // 12)
    with pytest.raises(DatagenError, match="rank 3"):
        PairLoader(data, rank=3)


def test_plan_covers_every_position_once():
    counts = [7, 0, 13, 4]
    order = [2, 0, 1, 3]
    pieces = plan.segments(counts, order, 0, 24)
    seen = collections.Counter((i, j) for i, a, b in pieces for j in range(a, b))
    assert set(seen) == {(i, j) for i, n in enumerate(counts) for j in range(n)}
    assert max(seen.values()) == 1
    wrapped = plan.segments(counts, order, 20, 30)  # pad: positions past 24 restart the order
    assert wrapped == [(3, 0, 4), (2, 0, 6)]
    per_worker = [plan.worker_range(5, 1, w, 2, 4) for w in range(2)]
    assert per_worker == [(20, 32, 3), (32, 40, 2)]
    order_out = plan.buffer_order(50, 8, seeding.py_random(0))
    assert sorted(order_out) == list(range(50)) and order_out != list(range(50))
    assert all(o <= k + 8 for k, o in enumerate(order_out))  # a buffer of 8 cannot reach further
    assert list(stages.shuffled(iter(range(50)), order_out, 10)) == order_out[10:]


@pytest.mark.parametrize("fmt", ["gnu", "pax", "webdataset"])
def test_tar_reader_reads_other_writers(tmp_path, fmt):
    import io
    import tarfile

    import webdataset as wds

    samples = [_sample(("k" * 120 if fmt != "webdataset" else "k") + str(i), i) for i in range(3)]
    path = tmp_path / "s.tar"
    if fmt == "webdataset":
        with wds.TarWriter(str(path)) as w:
            for key, parts in samples:
                w.write({"__key__": key, **parts})
    else:
        with tarfile.open(path, "w", format=tarfile.GNU_FORMAT if fmt == "gnu" else tarfile.PAX_FORMAT) as tar:
            for key, parts in samples:
                for ext, data in parts.items():
                    ti = tarfile.TarInfo(f"{key}.{ext}")
                    ti.size = len(data)
                    tar.addfile(ti, io.BytesIO(data))
    with open(path, "rb") as f:
        got = list(tar_samples(f))
    assert [(k, p) for k, p, _ in got] == samples and not any(bad for _, _, bad in got)
    with open(path, "rb") as f:
        assert [k for k, _, _ in tar_samples(f, 1, 2)] == [samples[1][0]]
    assert sources.scan_shard(str(path)) == (3, None)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 3 // 5])  # cut inside a sample
    n, problem = sources.scan_shard(str(path))
    assert n < 3 and problem


def test_workers_survive_opencv_threads_in_parent(data):
    """A parent whose OpenCV thread pool is running (as after any cv2 work) must not hang its workers."""
    import subprocess

    code = (
        "import cv2, numpy as np\n"
        "x = np.zeros((1024, 2048, 3), np.uint8)\n"
        "m = (np.random.rand(2, 512, 512) * 1000).astype(np.float32)\n"
        "for _ in range(3): cv2.remap(x, m[0], m[1], cv2.INTER_LINEAR)  # starts the pool\n"
        "from datagen.loader import PairLoader\n"
        f"ld = PairLoader({str(data)!r}, batch_size=4, image_size=32, num_workers=2, world_size=1)\n"
        "print(sum(len(b['pair_id']) for b in ld))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.split()[-1]) == N // 4 * 4


def test_dct_scaled_decode(tmp_path):
    """JPEGs at least 2x the training size decode at reduced scale; the pixels stay close to a full
    decode + INTER_AREA, and anything else takes the full path."""
    rng = np.random.default_rng(0)
    smooth = cv2.GaussianBlur(rng.integers(0, 256, (256, 192, 3), dtype=np.uint8), (0, 0), 3)
    data = _jpeg(smooth)
    assert jpeg_size(data) == (256, 192)
    assert jpeg_size(b"not a jpeg") is None and jpeg_size(data[:4]) is None
    assert [decode.dct_factor(256, 256, s) for s in (128, 64, 32, 16, 129, 300)] == [2, 4, 8, 8, 1, 1]
    assert decode.dct_factor(256, 192, 96) == 2 and decode.dct_factor(256, 190, 96) == 1  # ceil(190/2) = 95 < 96
    full = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    for size in (96, 64, 32):
        exact = decode.decode_image(data, size, dct=False)
        assert np.array_equal(exact, cv2.resize(full, (size, size), interpolation=cv2.INTER_AREA))
        fast = decode.decode_image(data, size)
        assert fast.shape == (size, size, 3) and fast.dtype == np.uint8
        diff = np.abs(fast.astype(int) - exact)
        assert diff.mean() < 2 and not np.array_equal(fast, exact)  # close, and really another path
    odd = _jpeg(smooth[:200, :150])  # 150 px is under 2 x 96: full decode
    assert np.array_equal(decode.decode_image(odd, 96), decode.decode_image(odd, 96, dct=False))
    png = cv2.imencode(".png", smooth)[1].tobytes()  # not a JPEG: decoded in full
    assert np.array_equal(decode.decode_image(png, 64), decode.decode_image(png, 64, dct=False))


def test_planes_match_reference_normalisation():
    rng = np.random.default_rng(1)
    imgs = [rng.integers(0, 256, (8, 8, 3), dtype=np.uint8) for _ in range(3)]
    rgb = np.stack([im[..., ::-1].transpose(2, 0, 1) for im in imgs])
    assert np.array_equal(slots.planar_rgb(imgs), rgb)
    for normalize in (True, False):
        out = np.full((3, 3, 8, 8), np.nan, np.float32)
        assert slots.planes(imgs, out, slots.blob_params(np.float32, normalize)) is out
        assert np.allclose(out, slots.normalise(rgb, normalize), atol=1e-5)


@pytest.mark.filterwarnings("ignore:This DataLoader will create")
def test_slots_handed_out_without_copy_never_overwritten(data):
    """Batches from the workers' shared-memory slots equal the in-process ones, even when the caller
    keeps every batch (past `keep`, batches are copied out so the workers never stall), and a slot
    goes back to its worker once its tensors are gone."""
    import gc

    kw = dict(batch_size=4, image_size=32, shuffle_buffer=8, seed=2, world_size=1)
    ref = list(PairLoader(data, num_workers=0, **kw))
    ld = PairLoader(data, num_workers=1, **kw)
    kept = list(ld)  # all 11 batches held: 2 share the slots, the rest are copies
    assert len(kept) == len(ref) == N // 4
    for a, b in zip(kept, ref):
        assert a["pair_id"] == b["pair_id"]
        for k in ("img1", "img2", "rotation", "rel_yaw_bin", "overlap"):
            assert torch.equal(a[k], b[k]), k
        assert a["img1"].dtype == torch.float32 and a["img1"].shape == (4, 3, 32, 32)
    ring = ld._ring
    assert len(ring.held[0]) == ring.keep  # the caller holds slots: the next epoch needs a new ring
    before = [b["img1"].clone() for b in kept]
    second = ids(ld)
    assert ld._ring is not ring and all(torch.equal(a["img1"], b) for a, b in zip(kept, before))
    del kept, a, b
    gc.collect()
    assert not any(ring.held)  # tensors gone: slots freed
    ring = ld._ring
    third = ids(ld)  # nothing held: the same ring serves the next epoch
    assert ld._ring is ring and set(flat(second)) == set(flat(third))


def test_parse_labels_reads_what_pair_writes():
    meta = {"pair_id": "a", "rel_yaw_bin": 359, "pitch1_bin": 0, "pitch2_bin": 17, "overlap": "small",
            "rotation": [0.5, -1e-3, 2.0, 0, 1, 0, -0.25, 3.5e10, 1], "translation": [1, 2, 3], "view1": "rotation",
            "view1_crc32": 0, "view2_crc32": 4294967295, "pair_run": "0123abcd"}
    want = {"rel_yaw_bin": 359, "pitch1_bin": 0, "pitch2_bin": 17, "overlap": 1,
            "rotation": [0.5, -1e-3, 2.0, 0.0, 1.0, 0.0, -0.25, 3.5e10, 1.0],
            "view1_crc32": 0, "view2_crc32": 4294967295, "pair_run": "0123abcd"}
    for text in (json.dumps(meta, separators=(",", ":")), json.dumps(meta, indent=2),
                 json.dumps({**meta, "rel_yaw_bin": 359.0}),  # an integral float is an integer
                 json.dumps({k: meta[k] for k in reversed(list(meta))})):
        assert decode.parse_labels(text.encode()) == want
    with pytest.raises(decode.SampleError, match="lacks overlap"):
        decode.parse_labels(json.dumps({k: v for k, v in meta.items() if k != "overlap"}).encode())


def _rewrite_json(shard, key, edit):
    """The shard again with sample `key`'s JSON replaced by edit(meta dict) (bytes: taken as they are)."""
    samples = []
    for k, parts in read_shard(shard):
        if k == key:
            new = edit(json.loads(parts["json"]))
            parts = {**parts, "json": new if isinstance(new, bytes) else json.dumps(new).encode()}
        samples.append((k, parts))
    write_shard(shard, samples)


BAD = {  # sample -> (its shard, the edit, what the warning must say)
    "p0002": ("train-000000.tar", lambda m: {**m, "rotation": m["rotation"][:8]}, "rotation 8 values"),
    "p0010": ("train-000001.tar", lambda m: {**m, "rel_yaw_bin": 999}, "rel_yaw_bin 999"),
    "p0030": ("train-000003.tar", lambda m: {**m, "pitch1_bin": -11}, "pitch1_bin -11"),
    "p0040": ("train-000004.tar", lambda m: b"NOTJSON!!!" + json.dumps(m).encode(), "JSON is not valid"),
}


@pytest.mark.parametrize("workers", [0, 2])
def test_bad_labels_skipped_counted_and_named(data, tmp_path, workers):
    root = tmp_path / "d"
    shutil.copytree(data, root)
    for key, (shard, edit, _) in BAD.items():
        _rewrite_json(root / "pairs" / shard, key, edit)
    kw = dict(batch_size=4, image_size=32, shuffle_buffer=8, num_workers=workers, world_size=1, ragged="pad")
    ld = PairLoader(root, **kw)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        batches = list(ld)
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    for key, (shard, _, problem) in BAD.items():
        assert any(f"{shard}: sample {key}: {problem}" in m for m in messages), (key, messages)
    assert len(batches) == len(ld) == len(list(PairLoader(data, **kw))) and all(len(b["pair_id"]) == 4 for b in batches)
    got = set(flat(b["pair_id"] for b in batches))
    assert got == ALL - set(BAD)
    assert ld.stats["bad_samples"] == len(BAD) and ld.stats["skipped_samples"] == len(BAD)
    for b in batches:  # nothing out of range reached a batch
        for k in ("rel_yaw_bin", "pitch1_bin", "pitch2_bin"):
            assert 0 <= int(b[k].min()) and int(b[k].max()) < 360
        assert b["rotation"].shape == (4, 3, 3) and torch.isfinite(b["rotation"]).all()


def test_parse_labels_rejects_every_bad_field():
    good = {"rel_yaw_bin": 3, "pitch1_bin": 0, "pitch2_bin": 359, "overlap": "none", "rotation": [1, 0, 0, 0, 1, 0, 0, 0, 1],
            "view1_crc32": 1, "view2_crc32": 2}
    assert decode.parse_labels(json.dumps(good).encode())["overlap"] == 2
    bad = [
        ({"rel_yaw_bin": 360}, "rel_yaw_bin 360"), ({"pitch2_bin": -1}, "pitch2_bin -1"),
        ({"pitch1_bin": 4.5}, "pitch1_bin 4.5"), ({"pitch1_bin": True}, "pitch1_bin True"),
        ({"rel_yaw_bin": "7"}, "rel_yaw_bin '7'"), ({"rel_yaw_bin": None}, "rel_yaw_bin None"),
        ({"overlap": "medium"}, "overlap 'medium'"), ({"overlap": 1}, "overlap 1"),
        ({"rotation": [1] * 10}, "rotation 10 values"), ({"rotation": "eye"}, "rotation 'eye'"),
        ({"rotation": [1, 0, 0, 0, 1, 0, 0, 0, float("nan")]}, "rotation 9 values"),
        ({"rotation": [1, 0, 0, 0, 1, 0, 0, 0, 1e39]}, "rotation 9 values"),  # inf as float32
        ({"rotation": [1, 0, 0, 0, 1, 0, 0, 0, "1"]}, "rotation 9 values"),
        ({"pair_run": 7}, "pair_run 7: expected a string"),
    ]
    for change, problem in bad:
        with pytest.raises(decode.SampleError, match=re.escape(problem)):
            decode.parse_labels(json.dumps({**good, **change}).encode())
    for text, problem in ((b"NOTJSON!!!" + json.dumps(good).encode(), "not valid"),
                          (json.dumps(good).encode() + b"}", "not valid"), (b"\xff\xfe\x00", "not valid"),
                          (b"[1, 2]", "a list, not an object"), (b"{}", "lacks rel_yaw_bin"),
                          (b"[" * 100_000 + b"]" * 100_000, "nested too deep"),  # RecursionError in json
                          (json.dumps({k: v for k, v in good.items() if k != "view2_crc32"}).encode(),
                           "lacks view2_crc32")):
        with pytest.raises(decode.SampleError, match=problem):
            decode.parse_labels(text)
    with pytest.raises(decode.SampleError, match="undecodable image"):
        decode.decode_image(b"", 32)
    with pytest.raises(decode.SampleError, match="undecodable image"):
        decode.decode_image(b"\xff\xd8 not really a jpeg", 32)


def test_missing_shards_fail_at_construction(data, tmp_path):
    root = tmp_path / "d"
    shutil.copytree(data, root)
    (root / "pairs" / "train-000003.tar").unlink()
    with pytest.raises(DatagenError, match=r"pairs/train-000003\.tar: named in .*pairs\.parquet"):
        PairLoader(root, num_workers=0)
    shutil.rmtree(root / "pairs")
    with pytest.raises(DatagenError, match=rf"{re.escape(str(root / 'pairs'))}/train-000000\.tar and 4 more.*"
                                           r"missing or empty"):
        PairLoader(root, num_workers=0)


def test_file_urls(data):
    kw = dict(batch_size=4, image_size=32, num_workers=0, ragged="pad", world_size=1, shuffle=False)
    ref = ids(PairLoader(data, **kw))
    assert ids(PairLoader(f"file://{data}", **kw)) == ref
    assert ids(PairLoader(f"file://{data}/pairs/train-{{000000..000004}}.tar", **kw)) == ref
    with pytest.raises(DatagenError, match="not a data folder"):
        PairLoader(f"file://{data}/nothing", **kw)


@pytest.mark.parametrize("workers", [0, 1])
def test_bug_in_decode_propagates(data, monkeypatch, workers):
    """A bug in our own decode (here a TypeError) ends the epoch; it is not taken for bad data."""
    def broken(*a):
        raise TypeError("a bug, not bad data")

    monkeypatch.setattr(decode, "dct_factor", broken)
    ld = PairLoader(data, batch_size=4, image_size=16, num_workers=workers, world_size=1)
    with pytest.raises(TypeError, match="a bug, not bad data"):
        list(ld)


def _own_images(data) -> dict:
    """pair_id -> (img1, img2) tensors as the loader gives them for the undamaged folder: the oracle
    for 'every sample has its own pictures'."""
    ld = PairLoader(data, batch_size=1, image_size=32, shuffle=False, num_workers=0, world_size=1, ragged="pad")
    return {b["pair_id"][0]: (b["img1"][0].clone(), b["img2"][0].clone()) for b in ld}


def _check_own(batches, own) -> list[str]:
    got = []
    for b in batches:
        for i, pid in enumerate(b["pair_id"]):
            assert torch.equal(b["img1"][i], own[pid][0]) and torch.equal(b["img2"][i], own[pid][1]), pid
            got.append(pid)
    return got


def _raw_shard(path, members) -> None:
    """A tar of these (name, bytes) members in this order (another writer, or a damaged one)."""
    import io
    import tarfile

    with tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as tar:
        for name, blob in members:
            ti = tarfile.TarInfo(name)
            ti.size = len(blob)
            tar.addfile(ti, io.BytesIO(blob))


@pytest.mark.parametrize("workers", [0, 2])
def test_another_samples_picture_is_a_counted_bad_sample(data, tmp_path, workers):
    """p0010's img1 replaced by p0011's (a valid JPEG, the shard rewritten whole): the crc32 its JSON
    records for view 1 says it is not its picture, so it is skipped, counted and named."""
    own = _own_images(data)
    root = tmp_path / "d"
    shutil.copytree(data, root)
    shard = root / "pairs" / "train-000001.tar"
    samples = dict(read_shard(shard))
    samples["p0010"] = {**samples["p0010"], "img1.jpg": samples["p0011"]["img1.jpg"]}
    write_shard(shard, list(samples.items()))
    ld = PairLoader(root, batch_size=4, image_size=32, num_workers=workers, world_size=1, ragged="pad")
    with pytest.warns(RuntimeWarning, match=r"train-000001.tar: sample p0010: img1.jpg: crc32 [0-9a-f]{8}, its manifest "
                                            r"records [0-9a-f]{8}: other bytes than the view it names"):
        got = _check_own(list(ld), own)
    assert "p0010" not in got and set(got) == ALL - {"p0010"}
    assert ld.stats["bad_samples"] == 1


@pytest.mark.parametrize("case", ["repeated", "interleaved", "missing"])
def test_members_that_are_not_whole_samples_are_counted_bad(data, tmp_path, case):
    """A shard whose members do not form whole samples (webdataset itself raises): p0002 given p0003's
    picture as a second img1, p0002's and p0003's members interleaved, or p0002's json missing. No
    sample is assembled from two; the broken ones are counted and named."""
    own = _own_images(data)
    root = tmp_path / "d"
    shutil.copytree(data, root)
    shard = root / "pairs" / "train-000000.tar"
    samples = read_shard(shard)
    members = [(f"{k}.{e}", b) for k, p in samples for e, b in p.items()]
    i2, i3 = (next(i for i, (n, _) in enumerate(members) if n.startswith(k)) for k in ("p0002.", "p0003."))
    if case == "repeated":  # p0003's img1 written under p0002's name
        members[i3] = ("p0002.img1.jpg", members[i3][1])
        bad = {"p0002": "p0002.img1.jpg appears twice", "p0003": "lacks img1.jpg"}
    elif case == "interleaved":
        members[i2:i3 + 3] = [members[i2], members[i3], members[i2 + 1], members[i2 + 2], members[i3 + 1],
                              members[i3 + 2]]
        bad = {"p0002": "members of p0002 are not together", "p0003": "members of p0003 are not together"}
    else:
        del members[i2 + 2]
        bad = {"p0002": "lacks json"}
    _raw_shard(shard, members)
    ld = PairLoader(root, batch_size=4, image_size=32, shuffle=False, num_workers=0, world_size=1, ragged="pad")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = _check_own(list(ld), own)
    messages = [str(w.message) for w in caught]
    assert not set(bad) & set(got) and ld.stats["bad_samples"] >= len(bad)
    for key, problem in bad.items():
        assert any(f"train-000000.tar: sample {key}: {problem}" in m for m in messages), (key, messages)


def test_deeply_nested_json_is_a_counted_bad_sample(data, tmp_path):
    """json.loads raises RecursionError, not ValueError, on deep nesting: still bad data."""
    root = tmp_path / "d"
    shutil.copytree(data, root)
    _rewrite_json(root / "pairs" / "train-000002.tar", "p0021", lambda m: b"[" * 200_000 + b"]" * 200_000)
    ld = PairLoader(root, batch_size=4, image_size=32, num_workers=1, world_size=1, ragged="pad")
    with pytest.warns(RuntimeWarning, match="train-000002.tar: sample p0021: JSON is nested too deep"):
        got = set(flat(ids(ld)))
    assert got == ALL - {"p0021"} and ld.stats["bad_samples"] == 1


def test_unfinished_pair_stage_refused(data, tmp_path):
    """dataset.json says the pair stage is still writing (killed between its shards and pairs.parquet):
    the shards may be of two runs; the loader, like the index store's, refuses with one line."""
    from datagen import FORMAT_VERSION

    root = tmp_path / "d"
    shutil.copytree(data, root)
    (root / "dataset.json").write_text(json.dumps({"format_version": FORMAT_VERSION,
                                                   "pair": {"status": "writing", "run": "x"}}))
    with pytest.raises(DatagenError, match=r"dataset.json: the pair stage did not finish \(status 'writing'\); "
                                           r"rerun `datagen pair`; the loader reads only a finished one"):
        PairLoader(root, num_workers=0)
