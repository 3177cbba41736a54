"""The one tar writer and reader (datagen.shards.tar), checked against Python's tarfile."""
import hashlib
import io
import tarfile

import numpy as np
import pytest

from datagen import DatagenError
from datagen.shards.tar import TarError, read_shard, tar_bytes, tar_members, tar_samples, write_shard


def _samples(n=7, seed=0):
    rng = np.random.default_rng(seed)
    return [(f"train-{i:08d}", {"img1.jpg": rng.bytes(int(rng.integers(1, 3000))), "img2.jpg": rng.bytes(512),
                                "json": b'{"i": %d}' % i}) for i in range(n)]


def _tarfile_bytes(samples):
    """What Python's tarfile writes for the same members (USTAR, mode 644, no owner, mtime 0): the oracle."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for key, parts in samples:
            for ext, data in parts.items():
                ti = tarfile.TarInfo(f"{key}.{ext}")
                ti.size, ti.mtime, ti.mode, ti.uid, ti.gid, ti.uname, ti.gname = len(data), 0, 0o644, 0, 0, "", ""
                tar.addfile(ti, io.BytesIO(data))
    return buf.getvalue()


@pytest.mark.parametrize("n", [0, 1, 7, 40])
def test_writer_bytes_equal_tarfile(tmp_path, n):
    samples = _samples(n)
    info = write_shard(tmp_path / "a.tar", samples)
    want = _tarfile_bytes(samples)
    got = (tmp_path / "a.tar").read_bytes()
    assert got == want
    assert tar_bytes(samples)[0] == want
    assert (info.count, info.size, info.sha256) == (n, len(want), hashlib.sha256(want).hexdigest())


def test_member_offsets_point_at_the_data(tmp_path):
    samples = _samples()
    info = write_shard(tmp_path / "a.tar", samples)
    data = (tmp_path / "a.tar").read_bytes()
    with tarfile.open(tmp_path / "a.tar") as tar:  # independent reader
        offsets = {ti.name: (ti.offset_data, ti.size) for ti in tar}
    for key, parts in samples:
        for ext, blob in parts.items():
            m = info.members[key][ext]
            assert (m.offset, m.size) == offsets[f"{key}.{ext}"]
            assert data[m.offset:m.offset + m.size] == blob
    with open(tmp_path / "a.tar", "rb") as f:
        assert {m.name: (m.offset, m.size) for m in tar_members(f)} == offsets


def test_reader_round_trip_and_ranges(tmp_path):
    samples = _samples()
    write_shard(tmp_path / "a.tar", samples)
    assert read_shard(tmp_path / "a.tar") == samples
    with open(tmp_path / "a.tar", "rb") as f:
        assert [(k, p) for k, p, bad in tar_samples(f, 2, 4) if bad is None] == samples[2:4]


def test_bad_keys_are_refused(tmp_path):
    with pytest.raises(ValueError, match="must not contain"):
        write_shard(tmp_path / "a.tar", [("a.b", {"json": b"{}"})])
    with pytest.raises(ValueError, match="duplicate"):
        write_shard(tmp_path / "a.tar", [("a", {"json": b"{}"}), ("a", {"json": b"{}"})])
    assert not (tmp_path / "a.tar").exists()


def test_reader_refuses_damage(tmp_path):
    samples = _samples(3)
    data = tar_bytes(samples)[0]
    cut = tmp_path / "cut.tar"
    cut.write_bytes(data[:1000])
    with pytest.raises(DatagenError, match="cut.tar: unreadable shard"):
        read_shard(cut)
    flipped = bytearray(data)
    flipped[10] ^= 0xFF  # inside the first header's name
    with pytest.raises(TarError, match="checksum"):
        list(tar_members(io.BytesIO(bytes(flipped))))
