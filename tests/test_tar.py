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


def _tarfile_pax_bytes(samples):
    """tarfile's PAX format (what it writes by default): a pax header before a name over 100 bytes."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for key, parts in samples:
            for ext, data in parts.items():
                ti = tarfile.TarInfo(f"{key}.{ext}")
                ti.size, ti.mtime, ti.mode, ti.uid, ti.gid, ti.uname, ti.gname = len(data), 0, 0o644, 0, 0, "", ""
                tar.addfile(ti, io.BytesIO(data))
    return buf.getvalue()


@pytest.mark.parametrize("length", [95, 101, 160, 240])
def test_long_member_names_read_back_by_tarfile_gnu_tar_and_webdataset(tmp_path, length):
    """Member names past ustar's 100 bytes get a pax header: tarfile's own bytes, and Python's
    tarfile, GNU tar, webdataset and our reader all read the names and data back."""
    import shutil
    import subprocess

    import webdataset as wds

    samples = [(("p" * (length - 10)) + f"_{i:04d}", {"jpg": bytes([i]) * (300 + i), "json": b'{"i": %d}' % i})
               for i in range(3)]
    info = write_shard(tmp_path / "a.tar", samples)
    data = (tmp_path / "a.tar").read_bytes()
    assert data == _tarfile_pax_bytes(samples)
    names = [f"{k}.{e}" for k, parts in samples for e in parts]
    assert max(map(len, names)) == length  # the .json member
    with tarfile.open(tmp_path / "a.tar") as tar:
        assert [(m.name, tar.extractfile(m).read()) for m in tar] == [(f"{k}.{e}", b) for k, p in samples
                                                                      for e, b in p.items()]
    for key, parts in samples:  # the offsets the manifests record point at the data
        for ext, blob in parts.items():
            m = info.members[key][ext]
            assert data[m.offset:m.offset + m.size] == blob
    assert read_shard(tmp_path / "a.tar") == samples
    got = [(s["__key__"], s["jpg"], s["json"]) for s in wds.WebDataset(str(tmp_path / "a.tar"), shardshuffle=False)]
    assert got == [(k, p["jpg"], p["json"]) for k, p in samples]
    if shutil.which("tar"):
        listed = subprocess.run(["tar", "-tf", str(tmp_path / "a.tar")], capture_output=True, text=True, check=True)
        assert listed.stdout.split() == names
        out = tmp_path / "x"
        out.mkdir()
        subprocess.run(["tar", "-xf", str(tmp_path / "a.tar"), "-C", str(out)], check=True)
        assert all((out / n).read_bytes() == samples[i // 2][1][n.rsplit(".", 1)[1]] for i, n in enumerate(names))


def test_member_names_must_be_file_names(tmp_path):
    """A member name is what `tar -x` creates: over 255 bytes or with a control character it is
    refused before anything is written (the one name check, storage.check_name)."""
    for key in ("k" * 252, "a\nb"):
        with pytest.raises(DatagenError, match="tar member .* cannot be a file name"):
            write_shard(tmp_path / "a.tar", [(key, {"json": b"{}"})])
    assert not (tmp_path / "a.tar").exists()


def _members(entries):
    """A tar of raw members [(name, data)] in this order (what another writer, or damage, makes)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for name, data in entries:
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tar.addfile(ti, io.BytesIO(data))
    return buf.getvalue()


@pytest.mark.parametrize("case", ["repeated", "interleaved"])
def test_members_that_are_not_whole_samples_are_never_merged(tmp_path, case):
    """A member repeated (k's image twice: the second is the next sample's) or members interleaved
    with another key's: the reader flags those samples instead of assembling one from two."""
    if case == "repeated":  # a.img1 twice, then b without its img1: a's labels must not get b's picture
        entries = [("a.img1.jpg", b"A1"), ("a.img2.jpg", b"A2"), ("a.json", b"{}"), ("a.img1.jpg", b"B1"),
                   ("b.img2.jpg", b"B2"), ("b.json", b"{}"), ("c.img1.jpg", b"C1"), ("c.img2.jpg", b"C2"),
                   ("c.json", b"{}")]
        want = {"a": "a.img1.jpg appears twice", "b": None, "c": None}
    else:
        entries = [("a.img1.jpg", b"A1"), ("b.img1.jpg", b"B1"), ("a.img2.jpg", b"A2"), ("a.json", b"{}"),
                   ("b.img2.jpg", b"B2"), ("b.json", b"{}"), ("c.img1.jpg", b"C1"), ("c.img2.jpg", b"C2"),
                   ("c.json", b"{}")]
        want = {"a": None, "b": None, "a ": "members of a are not together", "b ": "members of b are not together",
                "c": None}
    got = list(tar_samples(io.BytesIO(_members(entries))))
    assert [s.key for s in got][-1] == "c" and got[-1].problem is None and got[-1].parts["img1.jpg"] == b"C1"
    for s in got[:-1]:  # every other run is either flagged or lacks a member: none is a whole sample
        whole = {"img1.jpg", "img2.jpg", "json"} <= set(s.parts)
        assert s.problem or not whole, s
        if s.problem:
            assert any(w and w in s.problem for w in want.values())
    (tmp_path / "d.tar").write_bytes(_members(entries))
    with pytest.raises(DatagenError, match=r"d.tar: damaged shard: (a.img1.jpg appears twice|members of a are not)"):
        read_shard(tmp_path / "d.tar")
