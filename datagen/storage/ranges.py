"""Random-access byte ranges of many files: what a reader by reference (the pair index store) needs.

Local files (and file://) are read with os.pread through a small LRU of open descriptors, so a
worker that jumps between a few hundred view shards keeps a bounded number open and pays one
syscall per range. URLs are read with ranged requests, a batch at once through fsspec's
cat_ranges (concurrent on async stores such as s3 and http).

A range that cannot be read is returned as a DatagenError naming the file, not raised: one
unreadable file must not lose the other ranges of a batch.
"""
from __future__ import annotations

import os
from collections import OrderedDict
from typing import Sequence

from datagen import DatagenError
from datagen.storage.urls import filesystem, is_url, local_path, reason

Range = tuple[str, int, int]  # (path or URL, offset, size)


class RangeReader:
    """Byte ranges of local files or URLs; `max_open` local descriptors at most (least recently
    used closed first). Not shared across processes: make one per worker, close it when done."""

    def __init__(self, max_open: int = 16):
        if max_open < 1:
            raise DatagenError(f"max_open must be >= 1, got {max_open}")
        self.max_open = int(max_open)
        self._fds: OrderedDict[str, int] = OrderedDict()
        self._fs: dict[str, tuple] = {}  # URL -> (filesystem, path inside it)

    def __enter__(self) -> "RangeReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        while self._fds:
            os.close(self._fds.popitem()[1])

    def open_files(self) -> list[str]:
        """The local files held open now, least recently used first."""
        return list(self._fds)

    def _fd(self, path: str) -> int:
        fd = self._fds.get(path)
        if fd is not None:
            self._fds.move_to_end(path)
            return fd
        fd = os.open(local_path(path), os.O_RDONLY)
        self._fds[path] = fd
        while len(self._fds) > self.max_open:
            os.close(self._fds.popitem(last=False)[1])
        return fd

    def forget(self, path: str) -> None:
        """Close `path`'s descriptor (after an error: a replaced file is opened afresh next time)."""
        fd = self._fds.pop(path, None)
        if fd is not None:
            os.close(fd)

    def _local(self, path: str, offset: int, size: int) -> bytes | DatagenError:
        try:
            data = os.pread(self._fd(path), size, offset) if size else b""
        except OSError as e:
            self.forget(path)
            return DatagenError(f"{path}: cannot read: {reason(e)}")
        if len(data) != size:
            self.forget(path)
            return DatagenError(f"{path}: truncated: wanted {size} bytes at {offset}, got {len(data)}")
        return data

    def read(self, path: str, offset: int, size: int) -> bytes:
        """One range; DatagenError naming the file when it cannot be read whole."""
        out = self.read_many([(path, offset, size)])[0]
        if isinstance(out, DatagenError):
            raise out
        return out

    def read_many(self, ranges: Sequence[Range]) -> list[bytes | DatagenError]:
        """The bytes of each range, in order, or a DatagenError for a range that could not be read
        whole (missing file, short read, request error)."""
        out: list = [None] * len(ranges)
        remote: dict[int, list[int]] = {}  # filesystem id -> indices
        fss: dict[int, object] = {}
        for i, (path, offset, size) in enumerate(ranges):
            if not is_url(path):
                out[i] = self._local(path, int(offset), int(size))
                continue
            try:
                fs, _ = self._remote(path)
            except DatagenError as e:
                out[i] = e
                continue
            remote.setdefault(id(fs), []).append(i)
            fss[id(fs)] = fs
        for key, idx in remote.items():
            fs = fss[key]
            paths = [self._fs[ranges[i][0]][1] for i in idx]
            starts = [int(ranges[i][1]) for i in idx]
            ends = [int(ranges[i][1]) + int(ranges[i][2]) for i in idx]
            try:
                got = fs.cat_ranges(paths, starts, ends, on_error="return")
            except Exception as e:  # the whole batch failed (e.g. no connection)
                got = [e] * len(idx)
            for i, data in zip(idx, got):
                path, offset, size = ranges[i]
                if isinstance(data, BaseException):
                    out[i] = DatagenError(f"{path}: cannot read: {reason(data)}")
                elif len(data) != size:
                    out[i] = DatagenError(f"{path}: truncated: wanted {size} bytes at {offset}, got {len(data)}")
                else:
                    out[i] = bytes(data)
        return out

    def _remote(self, url: str):
        got = self._fs.get(url)
        if got is None:
            got = self._fs[url] = filesystem(url)
        return got
