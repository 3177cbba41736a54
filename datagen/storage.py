"""File access for outputs and inputs: local paths or fsspec URLs (s3://, gs://, memory://, ...).

Every stage writes through here so that nothing is left half-written under a final name:
a local write goes to a temporary file beside the target, then os.replace; a write to object
storage is buffered and sent as one PUT (an object appears whole or not at all).
S3 endpoints come from the usual places: AWS_ENDPOINT_URL / AWS_ENDPOINT_URL_S3 (botocore), or
fsspec's config (e.g. FSSPEC_S3_ENDPOINT_URL); credentials from AWS_* variables or ~/.aws.
"""
from __future__ import annotations

import contextlib
import io
import os
import posixpath
import re
import tempfile
from pathlib import Path
from typing import IO, Iterator

from datagen import DatagenError

# Stores where a "folder" is only a key prefix: makedirs must not create buckets there.
_OBJECT_STORES = {"s3", "s3a", "gs", "gcs", "az", "abfs", "abfss", "adl", "oss", "r2"}
_TMP = re.compile(r"\.tmp-")  # marks a temporary name (left behind only by a killed process)


def is_url(path: str | os.PathLike) -> bool:
    """True for a URL handled by fsspec; plain paths and file:// URLs are local."""
    s = os.fspath(path)
    return "://" in s and not s.startswith("file://")


def _local(path: str | os.PathLike) -> Path:
    s = os.fspath(path)
    return Path(s[len("file://"):] if s.startswith("file://") else s)


def _fs(path: str | os.PathLike):
    """(filesystem, path inside it) for a URL."""
    try:
        import fsspec
    except ImportError as e:  # pragma: no cover - fsspec is a dependency of the s3 extra
        raise DatagenError(f"{path}: URLs need fsspec: pip install 'datagen[s3]'") from e
    url = os.fspath(path)
    protocol = url.split("://", 1)[0]
    kw = {}
    if protocol in ("s3", "s3a"):
        # Older botocore ignores AWS_ENDPOINT_URL; pass it explicitly (a local S3, MinIO, moto...).
        endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
        if endpoint:
            kw["client_kwargs"] = {"endpoint_url": endpoint}
    try:
        fs, p = fsspec.core.url_to_fs(url, **kw)
    except ImportError as e:
        raise DatagenError(f"{path}: no filesystem for {protocol}:// ({e}); for s3: pip install 'datagen[s3]'") from e
    except ValueError as e:
        raise DatagenError(f"{path}: {e}") from e
    return fs, p


def _why(e: BaseException) -> str:
    return getattr(e, "strerror", None) or str(e) or type(e).__name__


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

    For a URL the bytes are buffered and sent in one PUT when the block ends. On any exception
    the temporary file is removed, nothing is uploaded, and `path` is untouched.
    """
    if is_url(path):
        yield from _atomic_write_remote(path, mode)
        return
    path = _local(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".tmp-", dir=path.parent)
    except OSError as e:
        raise DatagenError(f"{path}: cannot write: {_why(e)}") from e
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs get the usual mode
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        _unlink(tmp)
        raise DatagenError(f"{path}: cannot write: {_why(e)}") from e
    except BaseException:
        _unlink(tmp)
        raise


def _atomic_write_remote(path, mode):
    buf = io.BytesIO() if "b" in mode else io.StringIO()
    yield buf
    data = buf.getvalue()
    if isinstance(data, str):
        data = data.encode("utf-8")
    fs, p = _fs(path)
    try:
        fs.pipe_file(p, data)  # one PUT (multipart above 100 MB, which also appears whole)
    except Exception as e:
        raise DatagenError(f"{path}: cannot write: {_why(e)}") from e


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
            fs, p = _fs(path)
            return fs.cat_file(p)
        return _local(path).read_bytes()
    except DatagenError:
        raise
    except Exception as e:  # OSError locally; botocore/aiohttp/... errors remotely
        raise DatagenError(f"{path}: cannot read: {_why(e)}") from e


def read_range(path: str | os.PathLike, offset: int, size: int) -> bytes:
    try:
        if is_url(path):
            fs, p = _fs(path)
            data = fs.cat_file(p, start=offset, end=offset + size) if size else b""
        else:
            with open(_local(path), "rb") as f:
                f.seek(offset)
                data = f.read(size)
    except DatagenError:
        raise
    except Exception as e:  # OSError locally; botocore/aiohttp/... errors remotely
        raise DatagenError(f"{path}: cannot read: {_why(e)}") from e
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
            fd = os.open(_local(path), os.O_RDONLY)
        except OSError as e:
            raise DatagenError(f"{path}: cannot read: {_why(e)}") from e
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


def join(base: str | os.PathLike, *parts: str) -> str:
    """Join path parts; a URL keeps its scheme and uses '/'."""
    if is_url(base):
        out = os.fspath(base).rstrip("/")
        for part in parts:
            part = str(part).strip("/")
            if part:
                out += "/" + part
        if "/." in out:  # a catalog's "../panos/x.jpg"
            scheme, rest = out.split("://", 1)
            out = f"{scheme}://{posixpath.normpath(rest)}"
        return out
    return str(Path(_local(base), *parts))


def exists(path: str | os.PathLike) -> bool:
    if is_url(path):
        fs, p = _fs(path)
        fs.invalidate_cache(p)  # another process (a worker) may have written it since
        try:
            return fs.exists(p)
        except Exception as e:
            raise DatagenError(f"{path}: cannot check: {_why(e)}") from e
    return _local(path).exists()


def size(path: str | os.PathLike) -> int:
    """Size in bytes of a file or object."""
    try:
        if is_url(path):
            fs, p = _fs(path)
            fs.invalidate_cache(p)
            return int(fs.size(p))
        return _local(path).stat().st_size
    except DatagenError:
        raise
    except Exception as e:  # OSError locally; botocore/aiohttp/... errors remotely
        raise DatagenError(f"{path}: cannot read: {_why(e)}") from e


def makedirs(path: str | os.PathLike) -> None:
    try:
        if is_url(path):
            fs, p = _fs(path)
            if not (set(fs.protocol if isinstance(fs.protocol, tuple) else (fs.protocol,)) & _OBJECT_STORES):
                fs.makedirs(p, exist_ok=True)
            return
        _local(path).mkdir(parents=True, exist_ok=True)
    except DatagenError:
        raise
    except Exception as e:  # OSError locally; botocore/aiohttp/... errors remotely
        raise DatagenError(f"{path}: cannot create folder: {_why(e)}") from e


def listdir(path: str | os.PathLike, *, temporary: bool = False) -> list[str]:
    """Names in a folder, sorted; [] when it does not exist.

    Temporary names (a killed writer's leftovers) are left out unless `temporary`.
    """
    if is_url(path):
        fs, p = _fs(path)
        fs.invalidate_cache(p)
        try:
            names = [x.rstrip("/").rsplit("/", 1)[-1] for x in fs.ls(p, detail=False)]
        except FileNotFoundError:
            names = []
        except Exception as e:
            raise DatagenError(f"{path}: cannot list: {_why(e)}") from e
        names = [n for n in names if n]
    else:
        pl = _local(path)
        names = [x.name for x in pl.iterdir()] if pl.is_dir() else []
    return sorted(n for n in names if temporary or not is_temporary(n))


def remove_temporaries(path: str | os.PathLike) -> list[str]:
    """Delete a killed run's temporary files in a folder; returns their names."""
    stale = [n for n in listdir(path, temporary=True) if is_temporary(n)]
    for n in stale:
        remove(join(path, n))
    return stale


def remove(path: str | os.PathLike) -> None:
    if is_url(path):
        fs, p = _fs(path)
        with contextlib.suppress(FileNotFoundError):
            try:
                fs.rm_file(p)
            except FileNotFoundError:
                raise
            except Exception as e:
                raise DatagenError(f"{path}: cannot remove: {_why(e)}") from e
        return
    try:
        _local(path).unlink()
    except FileNotFoundError:
        pass
    except OSError as e:
        raise DatagenError(f"{path}: cannot remove: {_why(e)}") from e


def open_read(path: str | os.PathLike) -> IO[bytes]:
    try:
        if is_url(path):
            fs, p = _fs(path)
            return fs.open(p, "rb")
        return open(_local(path), "rb")
    except DatagenError:
        raise
    except Exception as e:  # OSError locally; botocore/aiohttp/... errors remotely
        raise DatagenError(f"{path}: cannot read: {_why(e)}") from e


class UrlPath:
    """A URL that acts enough like pathlib.Path for the stages: `/`, name, parent, exists, stat...

    os.fspath() gives the URL back, so every function here (and pyarrow) accepts it; never wrap
    it in pathlib.Path, which would turn 's3://b' into 's3:/b'.
    """

    def __init__(self, url: str):
        scheme, _, rest = os.fspath(url).partition("://")
        self._url = f"{scheme}://{rest.rstrip('/')}"

    def __fspath__(self) -> str:
        return self._url

    __str__ = __fspath__

    def __repr__(self) -> str:
        return f"UrlPath({self._url!r})"

    def __eq__(self, other) -> bool:
        return isinstance(other, UrlPath) and other._url == self._url

    def __hash__(self) -> int:
        return hash(self._url)

    def __truediv__(self, part) -> "UrlPath":
        return UrlPath(join(self._url, os.fspath(part)))

    @property
    def name(self) -> str:
        return self._url.split("://", 1)[1].rsplit("/", 1)[-1]

    @property
    def suffix(self) -> str:
        return os.path.splitext(self.name)[1]

    @property
    def stem(self) -> str:
        return os.path.splitext(self.name)[0]

    @property
    def parent(self) -> "UrlPath":
        scheme, rest = self._url.split("://", 1)
        return UrlPath(f"{scheme}://{rest.rsplit('/', 1)[0]}") if "/" in rest else self

    def expanduser(self) -> "UrlPath":
        return self

    def resolve(self) -> "UrlPath":
        return self

    def exists(self) -> bool:
        return exists(self._url)

    def is_dir(self) -> bool:
        fs, p = _fs(self._url)
        fs.invalidate_cache(p)
        return bool(fs.isdir(p))

    def is_file(self) -> bool:
        fs, p = _fs(self._url)
        fs.invalidate_cache(p)
        return bool(fs.isfile(p))

    def stat(self):
        return os.stat_result((0, 0, 0, 0, 0, 0, size(self._url), 0, 0, 0))

    def iterdir(self) -> Iterator["UrlPath"]:
        return iter([self / n for n in listdir(self._url)])

    def read_bytes(self) -> bytes:
        return read_bytes(self._url)

    def mkdir(self, parents: bool = False, exist_ok: bool = False) -> None:
        makedirs(self._url)

    def unlink(self, missing_ok: bool = False) -> None:
        remove(self._url)


def path(base: str | os.PathLike, *parts: str) -> "Path | UrlPath":
    """pathlib.Path for a local path, UrlPath for a URL (s3://, gs://, memory://, ...)."""
    if is_url(base):
        return UrlPath(join(base, *parts))
    return Path(_local(base), *parts)


def check_output_path(value: str | os.PathLike | None, option: str) -> str:
    """A path given for a command-line option, refused when empty or only whitespace (it would mean
    the current folder). Returns it unchanged; usable for input options too."""
    s = "" if value is None else os.fspath(value)
    if not s.strip():
        raise DatagenError(f"{option} {s!r}: an empty path is not allowed (use . for the current folder)")
    return s
