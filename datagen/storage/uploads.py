"""Writes to object storage: an object appears whole when its writer's block ends, or not at all.

On S3 the bytes stream out as a multipart upload, REMOTE_BLOCK at a time, which S3 shows under the
object's name only when it completes (or one PUT when small): a writer holds a few parts in memory
whatever the object's size. A failure or an exception inside the block aborts the upload. Other
fsspec stores get the bytes in one PUT when the block ends (buffered in memory): their uploads are
not known to stay invisible until complete.
"""
from __future__ import annotations

import contextlib
import io
import os
from typing import IO, Iterator

from datagen import DatagenError
from datagen.storage.urls import filesystem, reason

# A multipart upload's part: what a writer holds in memory (plus one copy while a part is sent).
# S3 takes parts of 5 MiB to 5 GiB and at most 10,000 of them: 16 MiB parts allow 156 GiB objects.
REMOTE_BLOCK = 16 << 20
STREAMED = {"s3", "s3a"}  # stores whose uploads appear only when complete (S3: PUT, CompleteMultipartUpload)


@contextlib.contextmanager
def atomic_upload(path, mode: str = "wb") -> Iterator[IO]:
    """A writer whose bytes appear at the URL `path` whole when the block ends, or not at all."""
    fs, p = filesystem(path)
    if os.fspath(path).split("://", 1)[0] not in STREAMED:
        yield from _buffered_put(path, fs, p, mode)
        return
    try:
        raw = fs.open(p, "wb", block_size=REMOTE_BLOCK)
    except Exception as e:
        raise DatagenError(f"{path}: cannot write: {reason(e)}") from e
    up = _Upload(raw, path)
    try:
        yield up if "b" in mode else io.TextIOWrapper(up, encoding="utf-8", write_through=True)
        up.finish()  # the last part, then CompleteMultipartUpload (or one PUT when small)
    except BaseException:
        # never raw.close() here: s3fs's close() (and its `with`) commits what was written so far
        with contextlib.suppress(Exception):
            raw.discard()  # AbortMultipartUpload: the parts sent are dropped
        raw.closed = True
        raise


class _Upload(io.RawIOBase):
    """The writer of one S3 upload: its errors (a part that fails to go) are DatagenError naming
    the object; the writer's own exceptions pass through unchanged."""

    def __init__(self, raw, path):
        self.raw, self.path = raw, path

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:
        try:
            return self.raw.write(data)
        except Exception as e:
            raise DatagenError(f"{self.path}: cannot write: {reason(e)}") from e

    def tell(self) -> int:
        return self.raw.tell()

    def finish(self) -> None:
        try:
            self.raw.close()
        except Exception as e:
            raise DatagenError(f"{self.path}: cannot write: {reason(e)}") from e

    def close(self) -> None:  # a wrapper's close (TextIOWrapper, pyarrow) never commits
        super().close()


def _buffered_put(path, fs, p, mode):
    buf = io.BytesIO() if "b" in mode else io.StringIO()
    yield buf
    data = buf.getvalue()
    if isinstance(data, str):
        data = data.encode("utf-8")
    try:
        fs.pipe_file(p, data)  # one PUT
    except Exception as e:
        raise DatagenError(f"{path}: cannot write: {reason(e)}") from e
