"""Reads and atomic writes of files and objects, listing, removal, streams."""
from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from typing import IO, Iterator

from datagen import DatagenError
from datagen.storage.uploads import atomic_upload
from datagen.storage.urls import filesystem, is_http, is_url, join, local_path, reason

# Stores where a "folder" is only a key prefix: makedirs must not create buckets there.
OBJECT_STORES = {"s3", "s3a", "gs", "gcs", "az", "abfs", "abfss", "adl", "oss", "r2"}
_TMP = re.compile(r"\.tmp-")  # marks a temporary name (left behind only by a killed process)
LOCK_NAME = ".datagen.lock"  # in an output folder while a command writes there (datagen/runtime/locks.py)


def is_temporary(name: str) -> bool:
    """A temporary name from atomic_write (a killed writer's leftover; never a final output)."""
    return bool(_TMP.search(os.path.basename(name)))


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Write to a temporary file beside `path`, fsync, then rename onto `path`.

    For a URL see storage.uploads: on S3 a multipart upload, visible only once complete. On any
    exception the temporary file is removed, the upload is aborted (nothing appears), and `path`
    is untouched.
    """
    if is_url(path):
        with atomic_upload(path, mode) as f:
            yield f
        return
    path = local_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".tmp-", dir=path.parent)
    except OSError as e:
        raise DatagenError(f"{path}: cannot write: {reason(e)}") from e
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs get the usual mode
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        _unlink(tmp)
        raise DatagenError(f"{path}: cannot write: {reason(e)}") from e
    except BaseException:
        _unlink(tmp)
        raise


def create_exclusive(path: str | os.PathLike, data: bytes) -> None:
    """Create a small file or object that must not exist yet: FileExistsError when it does.

    Locally O_EXCL; on object storage a conditional PUT (If-None-Match on S3), or, on a store
    without one, a check then a write (the caller reads back to detect a lost race).
    """
    try:
        if not is_url(path):
            with open(local_path(path), "xb") as f:
                f.write(data)
            return
        fs, p = filesystem(path)
        try:
            with fs.open(p, "xb") as f:
                f.write(data)
        except (ValueError, NotImplementedError, TypeError):  # no exclusive mode in this store
            if fs.exists(p):
                raise FileExistsError(p) from None
            fs.pipe_file(p, data)
    except (FileExistsError, DatagenError):
        raise
    except Exception as e:  # OSError locally; botocore/aiohttp/... errors remotely
        raise DatagenError(f"{path}: cannot create: {reason(e)}") from e


def _unlink(p: str) -> None:
    with contextlib.suppress(OSError):
        os.unlink(p)


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_write(path) as f:
        f.write(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def read_bytes(path: str | os.PathLike) -> bytes:
    try:
        if is_url(path):
            fs, p = filesystem(path)
            return fs.cat_file(p)
        return local_path(path).read_bytes()
    except DatagenError:
        raise
    except Exception as e:  # OSError locally; botocore/aiohttp/... errors remotely
        raise DatagenError(f"{path}: cannot read: {reason(e)}") from e


def read_range(path: str | os.PathLike, offset: int, size: int) -> bytes:
    try:
        if is_url(path):
            fs, p = filesystem(path)
            data = fs.cat_file(p, start=offset, end=offset + size) if size else b""
        else:
            with open(local_path(path), "rb") as f:
                f.seek(offset)
                data = f.read(size)
    except DatagenError:
        raise
    except Exception as e:  # OSError locally; botocore/aiohttp/... errors remotely
        raise DatagenError(f"{path}: cannot read: {reason(e)}") from e
    if len(data) != size:
        raise DatagenError(f"{path}: truncated: wanted {size} bytes at {offset}, got {len(data)}")
    return data


def read_ranges(path: str | os.PathLike, ranges: list[tuple[int, int]], gap: int = 1 << 16,
                max_block: int = 1 << 24) -> dict[tuple[int, int], memoryview]:
    """{(offset, size): bytes} for byte ranges of one file; nearby ranges are read as one block
    (few syscalls, no seeks back; remotely one ranged GET per block)."""
    out: dict[tuple[int, int], memoryview] = {}
    todo = sorted(set(ranges))
    fd = None
    if not is_url(path):
        try:
            fd = os.open(local_path(path), os.O_RDONLY)
        except OSError as e:
            raise DatagenError(f"{path}: cannot read: {reason(e)}") from e
    try:
        i = 0
        while i < len(todo):
            j, lo, hi = i, todo[i][0], todo[i][0] + todo[i][1]
            while j + 1 < len(todo) and todo[j + 1][0] - hi <= gap and todo[j + 1][0] + todo[j + 1][1] - lo <= max_block:
                j += 1
                hi = max(hi, todo[j][0] + todo[j][1])
            block = os.pread(fd, hi - lo, lo) if fd is not None else read_range(path, lo, hi - lo)
            if len(block) != hi - lo:
                raise DatagenError(f"{path}: truncated: wanted bytes {lo}..{hi}, got {len(block)}")
            mv = memoryview(block)
            for off, size in todo[i:j + 1]:
                out[(off, size)] = mv[off - lo: off - lo + size]
            i = j + 1
    finally:
        if fd is not None:
            os.close(fd)
    return out


def exists(path: str | os.PathLike) -> bool:
    if is_http(path):  # a HEAD request by urllib, as open_stream reads: no fsspec needed
        import urllib.error
        import urllib.request

        try:
            with urllib.request.urlopen(urllib.request.Request(os.fspath(path), method="HEAD"), timeout=60.0):
                return True
        except urllib.error.HTTPError as e:
            if e.code in (404, 410):
                return False
            raise DatagenError(f"{path}: cannot check: HTTP {e.code} {e.reason}") from e
        except Exception as e:
            raise DatagenError(f"{path}: cannot check: {reason(e)}") from e
    if is_url(path):
        fs, p = filesystem(path)
        fs.invalidate_cache(p)  # another process (a worker) may have written it since
        try:
            return fs.exists(p)
        except Exception as e:
            raise DatagenError(f"{path}: cannot check: {reason(e)}") from e
    return local_path(path).exists()


def size(path: str | os.PathLike) -> int:
    """Size in bytes of a file or object."""
    try:
        if is_url(path):
            fs, p = filesystem(path)
            fs.invalidate_cache(p)
            return int(fs.size(p))
        return local_path(path).stat().st_size
    except DatagenError:
        raise
    except Exception as e:  # OSError locally; botocore/aiohttp/... errors remotely
        raise DatagenError(f"{path}: cannot read: {reason(e)}") from e


def makedirs(path: str | os.PathLike) -> None:
    try:
        if is_url(path):
            fs, p = filesystem(path)
            if not (set(fs.protocol if isinstance(fs.protocol, tuple) else (fs.protocol,)) & OBJECT_STORES):
                fs.makedirs(p, exist_ok=True)
            return
        local_path(path).mkdir(parents=True, exist_ok=True)
    except DatagenError:
        raise
    except Exception as e:  # OSError locally; botocore/aiohttp/... errors remotely
        raise DatagenError(f"{path}: cannot create folder: {reason(e)}") from e


def listdir(path: str | os.PathLike, *, temporary: bool = False) -> list[str]:
    """Names in a folder, sorted; [] when it does not exist.

    Temporary names (a killed writer's leftovers) are left out unless `temporary`.
    """
    if is_url(path):
        fs, p = filesystem(path)
        fs.invalidate_cache(p)
        try:
            names = [x.rstrip("/").rsplit("/", 1)[-1] for x in fs.ls(p, detail=False)]
        except FileNotFoundError:
            names = []
        except Exception as e:
            raise DatagenError(f"{path}: cannot list: {reason(e)}") from e
        names = [n for n in names if n]
    else:
        pl = local_path(path)
        names = [x.name for x in pl.iterdir()] if pl.is_dir() else []
    return sorted(n for n in names if temporary or not is_temporary(n))


def list_sizes(path: str | os.PathLike) -> dict[str, int]:
    """{name: size in bytes} of the files in a folder, from one listing; {} when it does not exist.
    Temporary names are left out. (http(s) cannot list: stat each file with size().)"""
    if is_url(path):
        fs, p = filesystem(path)
        fs.invalidate_cache(p)
        try:
            entries = fs.ls(p, detail=True)
        except FileNotFoundError:
            entries = []
        except Exception as e:
            raise DatagenError(f"{path}: cannot list: {reason(e)}") from e
        out = {e["name"].rstrip("/").rsplit("/", 1)[-1]: int(e.get("size") or 0)
               for e in entries if e.get("type", "file") == "file"}
    else:
        pl = local_path(path)
        try:
            with os.scandir(pl) as it:
                out = {e.name: e.stat().st_size for e in it if e.is_file()}
        except FileNotFoundError:
            out = {}
        except OSError as e:
            raise DatagenError(f"{path}: cannot list: {reason(e)}") from e
    return {n: v for n, v in sorted(out.items()) if n and not is_temporary(n)}


def remove_temporaries(path: str | os.PathLike) -> list[str]:
    """Delete a killed run's temporary files in a folder; returns their names. A folder that is a
    symbolic link is refused (what it points at was not made by this command)."""
    refuse_link(path)
    stale = [n for n in listdir(path, temporary=True) if is_temporary(n)]
    for n in stale:
        remove(join(path, n))
    return stale


def refuse_link(*paths: str | os.PathLike) -> None:
    """Refuse, in one line, a folder a command writes or deletes in that is a symbolic link:
    writing through it would change files this command did not make. (Object stores have none.)"""
    for path in paths:
        if not is_url(path) and local_path(path).is_symlink():
            raise DatagenError(f"{path}: is a symbolic link; datagen writes only into folders it made "
                               f"(replace the link with a folder)")


def remove_tree(folder: str | os.PathLike) -> None:
    """Delete a folder and everything under it, on disk or object storage. Never through a link: a
    link inside is removed, not what it points at (shutil.rmtree); a folder that is a link is refused."""
    if is_url(folder):
        for name in listdir(folder, temporary=True):
            p = join(folder, name)
            fs, q = filesystem(p)
            if fs.isdir(q):
                remove_tree(p)
            else:
                remove(p)
        return
    refuse_link(folder)
    try:
        shutil.rmtree(local_path(folder))
    except FileNotFoundError:
        pass
    except OSError as e:
        raise DatagenError(f"{folder}: cannot remove: {reason(e)}") from e


def remove(path: str | os.PathLike) -> None:
    if is_url(path):
        fs, p = filesystem(path)
        with contextlib.suppress(FileNotFoundError):
            try:
                fs.rm_file(p)
            except FileNotFoundError:
                raise
            except Exception as e:
                raise DatagenError(f"{path}: cannot remove: {reason(e)}") from e
        return
    try:
        local_path(path).unlink()
    except FileNotFoundError:
        pass
    except OSError as e:
        raise DatagenError(f"{path}: cannot remove: {reason(e)}") from e


def open_read(path: str | os.PathLike) -> IO[bytes]:
    try:
        if is_url(path):
            fs, p = filesystem(path)
            return fs.open(p, "rb")
        return open(local_path(path), "rb")
    except DatagenError:
        raise
    except Exception as e:  # OSError locally; botocore/aiohttp/... errors remotely
        raise DatagenError(f"{path}: cannot read: {reason(e)}") from e


class _RemoteStream:
    """A remote reader whose read errors are OSError naming the URL (fsspec and http raise their own
    exception types; the loader treats an unreadable stream like a corrupt shard, and only that)."""

    def __init__(self, raw, path: str):
        self.raw, self.path = raw, path

    def __getattr__(self, name):  # seek, seekable, close...
        return getattr(self.raw, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.raw.close()

    def read(self, n: int = -1) -> bytes:
        try:
            return self.raw.read(n)
        except OSError:
            raise
        except Exception as e:
            raise OSError(f"{self.path}: cannot read: {reason(e)}") from e


def open_stream(path: str | os.PathLike, buffer_size: int = 1 << 20, timeout: float = 60.0) -> IO[bytes]:
    """A binary reader for one pass from start to end: a local file (file:// too) with a large
    buffer (members are read one by one, most under 1 MiB), http(s) streamed by urllib (no fsspec
    needed; not seekable, so skipped data is read), anything else through fsspec. Opening fails
    with DatagenError naming the path; a remote read error is an OSError naming it."""
    try:
        if not is_url(path):
            return open(local_path(path), "rb", buffering=buffer_size)
        if is_http(path):
            import urllib.request

            return _RemoteStream(urllib.request.urlopen(os.fspath(path), timeout=timeout), os.fspath(path))
        fs, p = filesystem(path)
        return _RemoteStream(fs.open(p, "rb"), os.fspath(path))
    except DatagenError:
        raise
    except Exception as e:  # OSError locally; urllib/botocore/aiohttp/... errors remotely
        raise DatagenError(f"{path}: cannot read: {reason(e)}") from e
