"""storage: local and object-storage writes are atomic; failures name the path and leave nothing."""
from __future__ import annotations

import errno
import io
import os
import subprocess
import sys
import tempfile

import pytest

from datagen import DatagenError, storage
from datagen.shards.tar import read_shard, write_shard


# ---- object storage (moto's S3 server) -----------------------------------------------------------

def test_s3_roundtrip(bucket):
    base = storage.join(bucket, "run", "views")
    assert base == f"{bucket}/run/views"
    storage.makedirs(base)  # a prefix: nothing to create, no error
    storage.write_bytes(storage.join(base, "a.bin"), b"0123456789")
    storage.write_text(storage.join(base, "b.txt"), "héllo")
    with storage.atomic_write(storage.join(base, "c.txt"), "w") as f:
        f.write("text mode")
    assert storage.listdir(base) == ["a.bin", "b.txt", "c.txt"]
    assert storage.read_bytes(storage.join(base, "a.bin")) == b"0123456789"
    assert storage.read_bytes(storage.join(base, "b.txt")).decode() == "héllo"
    assert storage.read_range(storage.join(base, "a.bin"), 3, 4) == b"3456"
    assert storage.size(storage.join(base, "a.bin")) == 10
    with storage.open_read(storage.join(base, "c.txt")) as f:
        f.seek(5)
        assert f.read() == b"mode"
    with pytest.raises(DatagenError, match="truncated"):
        storage.read_range(storage.join(base, "a.bin"), 8, 4)
    storage.remove(storage.join(base, "a.bin"))
    storage.remove(storage.join(base, "a.bin"))  # already gone: fine
    assert not storage.exists(storage.join(base, "a.bin"))
    assert storage.listdir(base) == ["b.txt", "c.txt"]
    assert storage.listdir(storage.join(bucket, "nothing-here")) == []


def test_s3_shard_roundtrip(bucket):
    samples = [("k0", {"jpg": b"\xff\xd8abc\xff\xd9", "json": b"{}"}), ("k1", {"jpg": b"\xff\xd8\xff\xd9"})]
    info = write_shard(storage.join(bucket, "s", "views-000000.tar"), samples)
    local = write_shard(os.path.join(tempfile.mkdtemp(), "views-000000.tar"), samples)
    assert info.sha256 == local.sha256
    data = storage.read_bytes(storage.join(bucket, "s", "views-000000.tar"))
    m = info.members["k0"]["jpg"]
    assert data[m.offset:m.offset + m.size] == b"\xff\xd8abc\xff\xd9"
    assert read_shard(storage.join(bucket, "s", "views-000000.tar")) == samples


def test_s3_failed_block_uploads_nothing(bucket):
    path = storage.join(bucket, "x", "out.tar")
    storage.write_bytes(path, b"old")
    with pytest.raises(RuntimeError):
        with storage.atomic_write(path) as f:
            f.write(b"new, half")
            raise RuntimeError("killed mid-write")
    assert storage.read_bytes(path) == b"old"
    with pytest.raises(RuntimeError):
        with storage.atomic_write(storage.join(bucket, "x", "fresh.tar")) as f:
            f.write(b"partial")
            raise RuntimeError("killed mid-write")
    assert storage.listdir(storage.join(bucket, "x")) == ["out.tar"]


def _drop(monkeypatch, calls):
    """S3 requests named in `calls` fail as if the connection dropped (both of s3fs's entry points)."""
    import botocore.exceptions
    import fsspec.asyn
    import s3fs

    real = s3fs.S3FileSystem._call_s3

    async def drop(self, method, *args, **kwargs):
        if method in calls:
            raise botocore.exceptions.ConnectionClosedError(endpoint_url=f"http://s3/{method}")
        return await real(self, method, *args, **kwargs)

    monkeypatch.setattr(s3fs.S3FileSystem, "_call_s3", drop)
    monkeypatch.setattr(s3fs.S3FileSystem, "call_s3", fsspec.asyn.sync_wrapper(drop))
    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "1")


def _uploads(bucket) -> list:
    """Multipart uploads begun and neither completed nor aborted."""
    import boto3
    c = boto3.client("s3", endpoint_url=os.environ["AWS_ENDPOINT_URL"])
    return c.list_multipart_uploads(Bucket=bucket.split("://")[1]).get("Uploads", [])


def test_s3_interrupted_upload(bucket, monkeypatch):
    """The connection drops during the PUT: a clear error naming the object, no object left."""
    _drop(monkeypatch, {"put_object"})
    path = storage.join(bucket, "y", "views-000001.tar")
    with pytest.raises(DatagenError, match=r"views-000001\.tar: cannot write"):
        storage.write_bytes(path, b"x" * 1000)
    monkeypatch.undo()
    assert not storage.exists(path)
    assert storage.listdir(storage.join(bucket, "y")) == []


@pytest.mark.parametrize("call", ["upload_part", "complete_multipart_upload"])
def test_s3_failed_multipart_upload_leaves_nothing(bucket, monkeypatch, call):
    """A part or the completion fails mid-way through a streamed write: one error naming the object,
    no object under its name (not even the parts sent), the upload aborted."""
    path = storage.join(bucket, "z", "pairs.parquet")
    storage.write_bytes(path, b"old")
    _drop(monkeypatch, {call})
    with pytest.raises(DatagenError, match=r"z/pairs\.parquet: cannot write: .*" + call):
        with storage.atomic_write(path) as f:
            for _ in range(3 * storage.uploads.REMOTE_BLOCK >> 20):
                f.write(b"y" * (1 << 20))
    monkeypatch.undo()
    assert storage.read_bytes(path) == b"old"
    assert _uploads(bucket) == []


def test_s3_exception_mid_write_aborts_the_upload(bucket):
    """The writer raises after parts went out: they never become the object (s3fs's own close()
    would have committed them), and the upload is aborted."""
    path = storage.join(bucket, "w", "runs.arrow")
    with pytest.raises(RuntimeError, match="killed"):
        with storage.atomic_write(path) as f:
            for _ in range(2 * storage.uploads.REMOTE_BLOCK >> 20):
                f.write(b"z" * (1 << 20))
            assert _uploads(bucket), "no part went out: the test does not test streaming"
            raise RuntimeError("killed mid-write")
    assert not storage.exists(path) and _uploads(bucket) == []


STREAM_CHILD = r"""
import hashlib, os, sys
from datagen import storage
from datagen.pairs.work import peak_rss
storage.uploads.REMOTE_BLOCK = 5 << 20  # S3's smallest part: the tightest bound
url, mib, hold = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "hold"
storage.write_bytes(url + ".warm", os.urandom(1 << 20))  # imports, the connection pool
base, h = peak_rss(), hashlib.sha256()
with storage.atomic_write(url) as f:
    for i in range(mib):
        chunk = os.urandom(1 << 20)
        h.update(chunk)
        f.write(chunk)
    if hold:  # parts sent, the upload not complete: wait to be killed
        print("sent", flush=True)
        sys.stdin.readline()
print(base, peak_rss(), h.hexdigest())
"""


def _stream_child(url, mib, hold=False):
    return subprocess.Popen([sys.executable, "-c", STREAM_CHILD, url, str(mib), "hold" if hold else "go"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow  # ~2 s: 96 MiB through the local S3 server
def test_s3_write_streams_in_bounded_memory(bucket):
    """A 96 MiB object written through atomic_write raises the writer's peak RSS by a bounded amount
    (a few parts), not by its size: measured +18 MiB with 5 MiB parts at 96 and at 192 MiB (VmHWM;
    the whole object buffered would be ~3x its size). The bytes arrive intact."""
    import hashlib
    url, mib = storage.join(bucket, "big", "pairs.parquet"), 96
    p = _stream_child(url, mib)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    base, peak, digest = out.split()
    grew = (int(peak) - int(base)) / 2 ** 20
    assert grew < 45 and mib > 2 * 45, f"peak RSS grew {grew:.0f} MiB writing {mib} MiB"
    h = hashlib.sha256()
    with storage.open_read(url) as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    assert storage.size(url) == mib << 20 and h.hexdigest() == digest
    storage.remove(url)  # the server holds objects in memory


def test_s3_write_killed_mid_upload_leaves_no_object(bucket):
    """kill -9 while a streamed write has sent parts: no object appears under its name."""
    url = storage.join(bucket, "k", "bucket-000000.arrow")
    p = _stream_child(url, 12, hold=True)
    try:
        assert p.stdout.readline() == "sent\n", p.stderr.read()
        assert _uploads(bucket), "no part went out"
        p.kill()
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert not storage.exists(url) and storage.listdir(storage.join(bucket, "k")) == ["bucket-000000.arrow.warm"]


def test_s3_missing_bucket_is_a_clear_error(s3_endpoint):
    with pytest.raises(DatagenError, match="no-such-bucket-zz/a.bin: cannot write"):
        storage.write_bytes("s3://no-such-bucket-zz/a.bin", b"data")
    with pytest.raises(DatagenError, match="no-such-bucket-zz/a.bin: cannot read"):
        storage.read_bytes("s3://no-such-bucket-zz/a.bin")


def test_endpoint_comes_from_the_environment(bucket, monkeypatch):
    """AWS_ENDPOINT_URL alone points s3:// at the local server (no code change for real S3)."""
    storage.write_bytes(f"{bucket}/e.bin", b"e")
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:1")  # nothing listens there
    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "1")
    with pytest.raises(DatagenError, match="e.bin: cannot read"):
        storage.read_bytes(f"{bucket}/e.bin")


def test_memory_url_and_join():
    storage.write_bytes("memory://dg-test/a/b.bin", b"xyz")
    assert storage.read_bytes(storage.join("memory://dg-test", "a", "b.bin")) == b"xyz"
    assert storage.join("memory://dg-test/", "/a/", "b.bin") == "memory://dg-test/a/b.bin"
    assert storage.join("/tmp/x", "a", "b") == "/tmp/x/a/b"
    assert not storage.is_url("file:///tmp/x") and storage.is_url("s3://b/k")


@pytest.mark.parametrize("where", ["local", "memory", "s3"])
def test_range_reader_and_list_sizes(where, tmp_path, request):
    """Random ranges of several files, a bounded number of local descriptors, failures per range."""
    base = {"local": str(tmp_path), "memory": "memory://dg-ranges",
            "s3": request.getfixturevalue("bucket") + "/r" if where == "s3" else None}[where]
    blobs = {f"f{i}.bin": bytes(range(i, i + 200)) for i in range(4)}
    for name, data in blobs.items():
        storage.write_bytes(storage.join(base, "d", name), data)
    storage.write_bytes(storage.join(base, "d", "x.tmp-123"), b"leftover")
    assert storage.list_sizes(storage.join(base, "d")) == {n: 200 for n in blobs}
    assert storage.list_sizes(storage.join(base, "nothing")) == {}
    want = [(n, off, size) for k, n in enumerate(sorted(blobs) * 3) for off, size in [(k * 7, 13 + k)]]
    with storage.RangeReader(max_open=2) as r:
        got = r.read_many([(storage.join(base, "d", n), off, size) for n, off, size in want])
        assert len(r.open_files()) <= 2
        assert got == [blobs[n][off:off + size] for n, off, size in want]
        bad = r.read_many([(storage.join(base, "d", "f0.bin"), 190, 20), (storage.join(base, "d", "gone.bin"), 0, 4),
                           (storage.join(base, "d", "f1.bin"), 5, 3)])
        assert isinstance(bad[0], DatagenError) and "f0.bin: truncated: wanted 20 bytes at 190, got 10" in str(bad[0])
        assert isinstance(bad[1], DatagenError) and "gone.bin" in str(bad[1])
        assert bad[2] == blobs["f1.bin"][5:8]
        with pytest.raises(DatagenError, match="gone.bin"):
            r.read(storage.join(base, "d", "gone.bin"), 0, 1)
    assert r.open_files() == []


# ---- local disk ---------------------------------------------------------------------------------

class _FullDisk(io.RawIOBase):
    """A file that accepts `room` bytes, then fails like a full disk."""

    def __init__(self, f, room):
        self.f, self.room = f, room

    def writable(self):
        return True

    def write(self, b):
        if len(b) > self.room:
            self.f.write(bytes(b[:self.room]))
            self.f.flush()
            self.room = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(b)
        return self.f.write(b)

    def fileno(self):
        return self.f.fileno()

    def flush(self):
        if not self.f.closed:
            self.f.flush()

    def close(self):
        self.f.close()
        super().close()


def test_disk_full_leaves_nothing(tmp_path, monkeypatch):
    real_fdopen = os.fdopen
    monkeypatch.setattr(storage.os, "fdopen", lambda fd, mode: _FullDisk(real_fdopen(fd, mode), 100))

    def writev(fd, buffers):  # the shard writer's gathered write fills the disk too
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(storage.os, "writev", writev)
    target = tmp_path / "views" / "views-000000.tar"
    with pytest.raises(DatagenError, match=r"views-000000\.tar: cannot write: No space left on device"):
        write_shard(target, [("k", {"jpg": b"\xff" * 5000})])
    assert os.listdir(target.parent) == []  # neither the final name nor the temporary file
    # an existing file is untouched by a failed overwrite
    monkeypatch.undo()
    storage.write_bytes(target, b"complete")
    monkeypatch.setattr(storage.os, "fdopen", lambda fd, mode: _FullDisk(real_fdopen(fd, mode), 3))
    with pytest.raises(DatagenError, match="No space left"):
        storage.write_bytes(target, b"much longer content")
    assert target.read_bytes() == b"complete" and os.listdir(target.parent) == ["views-000000.tar"]


def test_disk_full_at_fsync(tmp_path, monkeypatch):
    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(storage.os, "fsync", full)
    with pytest.raises(DatagenError, match=r"m\.parquet: cannot write: No space left"):
        storage.write_bytes(tmp_path / "m.parquet", b"x" * 10)
    assert os.listdir(tmp_path) == []


def test_permission_denied_creating_the_file(tmp_path, monkeypatch):
    """A read-only folder (simulated: tests run as root, which bypasses the mode bits)."""
    def denied(*a, **k):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))
    monkeypatch.setattr(storage.tempfile, "mkstemp", denied)
    with pytest.raises(DatagenError, match=r"views\.parquet: cannot write: Permission denied"):
        storage.write_bytes(tmp_path / "views.parquet", b"x")
    assert os.listdir(tmp_path) == []


def test_permission_denied_on_rename(tmp_path, monkeypatch):
    def denied(a, b):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))
    monkeypatch.setattr(storage.os, "replace", denied)
    with pytest.raises(DatagenError, match=r"x\.tar: cannot write: Permission denied"):
        storage.write_bytes(tmp_path / "x.tar", b"data")
    assert os.listdir(tmp_path) == []


def test_path_under_a_file(tmp_path):
    (tmp_path / "f").write_bytes(b"")
    with pytest.raises(DatagenError, match=r"f/sub/x\.bin: cannot write"):
        storage.write_bytes(tmp_path / "f" / "sub" / "x.bin", b"data")
    with pytest.raises(DatagenError, match="cannot create folder"):
        storage.makedirs(tmp_path / "f" / "sub")


def test_interrupted_local_write_leaves_no_final_name(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with storage.atomic_write(tmp_path / "a.tar") as f:
            f.write(b"half")
            raise KeyboardInterrupt
    assert os.listdir(tmp_path) == []


def test_temporaries_are_hidden_and_removable(tmp_path):
    storage.write_bytes(tmp_path / "views-000000.tar", b"ok")
    (tmp_path / "views-000001.tar.tmp-abc123").write_bytes(b"killed")  # a kill -9 leftover
    assert storage.listdir(tmp_path) == ["views-000000.tar"]
    assert storage.listdir(tmp_path, temporary=True) == ["views-000000.tar", "views-000001.tar.tmp-abc123"]
    assert storage.remove_temporaries(tmp_path) == ["views-000001.tar.tmp-abc123"]
    assert sorted(os.listdir(tmp_path)) == ["views-000000.tar"]


# ---- file:// URLs are local; open_stream ----------------------------------------------------------

def test_file_urls_are_local(tmp_path):
    url = f"file://{tmp_path}"
    assert not storage.is_url(url) and not storage.is_http(url) and storage.is_http("HTTPS://h/x")
    assert not storage.is_http(tmp_path / "http")  # a local name is never a URL
    storage.write_bytes(storage.join(url, "sub", "a.bin"), b"0123456789")
    assert (tmp_path / "sub" / "a.bin").read_bytes() == b"0123456789"
    assert storage.join(url, "sub") == str(tmp_path / "sub")
    assert storage.exists(f"{url}/sub/a.bin") and storage.listdir(f"{url}/sub") == ["a.bin"]
    assert storage.read_bytes(f"{url}/sub/a.bin") == b"0123456789"
    assert storage.path(url, "sub").is_dir()
    with storage.open_stream(f"{url}/sub/a.bin") as f:
        assert f.seekable() and f.read(3) == b"012"
        f.seek(2, os.SEEK_CUR)
        assert f.read() == b"56789"
    with pytest.raises(DatagenError, match=r"nothing\.bin: cannot read"):
        storage.open_stream(f"{url}/nothing.bin")


def test_open_stream_remote_errors_are_os_errors(monkeypatch):
    import fsspec

    fs = fsspec.filesystem("memory")
    fs.pipe("/stream/a.bin", b"abcdef")
    with storage.open_stream("memory://stream/a.bin") as f:
        assert f.read(2) == b"ab" and f.seekable()
        f.seek(1, os.SEEK_CUR)
        assert f.read() == b"def"

    class Broken(io.BytesIO):
        def read(self, n=-1):
            raise RuntimeError("connection reset by a library")

    monkeypatch.setattr(type(fs), "_open", lambda self, path, mode="rb", **kw: Broken(b""))
    with storage.open_stream("memory://stream/a.bin") as f:
        with pytest.raises(OSError, match=r"memory://stream/a\.bin: cannot read: connection reset"):
            f.read(1)
    with pytest.raises(DatagenError, match="cannot read"):
        storage.open_stream("http://127.0.0.1:9/nothing.tar", timeout=5)  # port 9: refused
