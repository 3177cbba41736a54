"""File access for outputs and inputs: atomic writes (temporary name, then rename).

Every stage writes through here so that nothing is left half-written under a final name.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator

from . import DatagenError


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Write to a temporary file beside `path`, fsync, then rename onto `path`.

    On any exception the temporary file is removed and `path` is untouched.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".tmp-", dir=path.parent)
    except OSError as e:
        raise DatagenError(f"{path}: cannot write: {e.strerror or e}") from e
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        _unlink(tmp)
        raise DatagenError(f"{path}: cannot write: {e.strerror or e}") from e
    except BaseException:
        _unlink(tmp)
        raise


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
        return Path(path).read_bytes()
    except OSError as e:
        raise DatagenError(f"{path}: cannot read: {e.strerror or e}") from e


def read_range(path: str | os.PathLike, offset: int, size: int) -> bytes:
    with open(path, "rb") as f:
        f.seek(offset)
        data = f.read(size)
    if len(data) != size:
        raise DatagenError(f"{path}: truncated: wanted {size} bytes at {offset}, got {len(data)}")
    return data


def join(base: str | os.PathLike, *parts: str) -> str:
    """Join path parts (a local path now; URLs later keep their scheme)."""
    return str(Path(base, *parts))


def exists(path: str | os.PathLike) -> bool:
    return Path(path).exists()


def makedirs(path: str | os.PathLike) -> None:
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DatagenError(f"{path}: cannot create folder: {e.strerror or e}") from e


def listdir(path: str | os.PathLike) -> list[str]:
    """Names in a folder, sorted; [] when it does not exist."""
    p = Path(path)
    return sorted(x.name for x in p.iterdir()) if p.is_dir() else []


def remove(path: str | os.PathLike) -> None:
    with contextlib.suppress(FileNotFoundError):
        Path(path).unlink()


def open_read(path: str | os.PathLike) -> IO[bytes]:
    try:
        return open(path, "rb")
    except OSError as e:
        raise DatagenError(f"{path}: cannot read: {e.strerror or e}") from e
