"""The one tar writer and the one tar reader of WebDataset shards.

A sample is a key (no dots or slashes) and members {extension: bytes}; the tar holds `<key>.<ext>`.
The writer builds USTAR headers directly (mode 644, no owner, mtime 0: the same samples give the same
bytes, exactly what Python's tarfile would write) and hands the pieces to one gathered write; tarfile's
addfile costs ~10x more per member. The reader walks headers without tarfile (~90 us a header there),
seeking over data it is not asked for; it reads what webdataset shards hold (ustar, GNU long names, pax
paths) and raises TarError on anything cut short or damaged.
"""
from __future__ import annotations

import hashlib
import os
import threading
from dataclasses import dataclass, field
from typing import Callable, Iterator, NamedTuple

from datagen import DatagenError, storage

BLOCK, RECORD = 512, 20 * 512
_ZEROS = memoryview(bytes(BLOCK))
_IOV_MAX = 1024


class TarError(Exception):
    """A damaged or cut-short tar."""


@dataclass
class Member:
    name: str
    offset: int  # of the data inside the tar
    size: int


@dataclass
class ShardInfo:
    path: str
    count: int
    size: int
    sha256: str
    members: dict[str, dict[str, Member]] = field(default_factory=dict)  # key -> ext -> member


def shard_name(prefix: str, index: int) -> str:
    return f"{prefix}-{index:06d}.tar"


# --- writing ---

def _header_template() -> tuple[bytearray, int]:
    h = bytearray(BLOCK)
    h[100:108] = b"0000644\0"
    h[108:116] = b"0000000\0"
    h[116:124] = b"0000000\0"
    h[136:148] = b"00000000000\0"
    h[148:156] = b"        "  # the checksum counts its own field as spaces
    h[156:157] = b"0"
    h[257:265] = b"ustar\x0000"
    return h, sum(h)


_HEADER, _HEADER_SUM = _header_template()


def ustar_header(name: str, size: int) -> bytes:
    n = name.encode("utf-8")
    if len(n) > 100 or size >= 8 ** 11:
        raise ValueError(f"member {name!r} needs a long-name or large-file header")
    h = bytearray(_HEADER)
    h[0:len(n)] = n
    sz = b"%011o\0" % size
    h[124:136] = sz
    h[148:156] = b"%06o\0 " % (_HEADER_SUM + sum(n) + sum(sz))
    return bytes(h)


def tar_pieces(samples: list[tuple[str, dict[str, bytes]]]) -> tuple[list, int, dict[str, dict[str, Member]]]:
    """The tar as a list of buffers (headers, data, padding, end), its size, and each member's place."""
    pieces: list = []
    members: dict[str, dict[str, Member]] = {}
    total = 0
    for key, parts in samples:
        if "." in key or "/" in key:
            raise ValueError(f"sample key {key!r} must not contain '.' or '/'")
        if key in members:
            raise ValueError(f"duplicate sample key {key!r}")
        members[key] = {}
        for ext, data in parts.items():
            size = len(data)
            name = f"{key}.{ext}"
            pieces.append(ustar_header(name, size))
            pieces.append(data)
            members[key][ext] = Member(name, total + BLOCK, size)
            pad = -size % BLOCK
            if pad:
                pieces.append(_ZEROS[:pad])
            total += BLOCK + size + pad
    end = 2 * BLOCK  # two zero blocks, then padding to a whole record (as tarfile writes)
    end += -(total + end) % RECORD
    pieces.append(bytes(end))
    return pieces, total + end, members


def tar_bytes(samples: list[tuple[str, dict[str, bytes]]]) -> tuple[bytes, dict[str, dict[str, Member]]]:
    pieces, _, members = tar_pieces(samples)
    return b"".join(pieces), members


def write_shard(path: str | os.PathLike, samples: list[tuple[str, dict[str, bytes]]]) -> ShardInfo:
    """Write one shard atomically (temporary name, then rename); sha256 computed while writing."""
    pieces, total, members = tar_pieces(samples)
    h = hashlib.sha256()

    def digest():  # hashlib drops the GIL on large buffers: hashing overlaps the writes and fsync
        for p in pieces:
            h.update(p)

    hasher = threading.Thread(target=digest, daemon=True)
    hasher.start()
    try:
        with storage.atomic_write(path) as f:
            if storage.is_url(path):  # object storage: atomic_write buffers and sends one PUT
                for p in pieces:
                    f.write(p)
            else:
                _gathered_write(f, pieces)
    finally:
        hasher.join()
    return ShardInfo(str(path), len(samples), total, h.hexdigest(), members)


def _gathered_write(f, pieces: list) -> None:
    f.flush()
    fd = f.fileno()
    for i in range(0, len(pieces), _IOV_MAX):
        batch = pieces[i:i + _IOV_MAX]
        done = os.writev(fd, batch)
        if done < sum(len(p) for p in batch):  # short write: finish the rest plainly
            f.write(b"".join(bytes(p) for p in batch)[done:])
            f.flush()


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    try:
        with storage.open_read(path) as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    except OSError as e:
        raise DatagenError(f"{path}: cannot read: {e.strerror or e}") from e
    return h.hexdigest()


# --- reading ---

class TarMember(NamedTuple):
    name: str
    offset: int  # of the data inside the tar
    size: int
    is_file: bool
    read: Callable[[], bytes]  # the data; a member not read is skipped


def _read(f, n: int) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise TarError(f"unexpected end of data (wanted {n} bytes, got {len(data)})")
    return data


def _skip(f, n: int, seekable: bool) -> None:
    if seekable:
        f.seek(n, os.SEEK_CUR)  # past the end is caught by the next header read
        return
    while n > 0:
        n -= len(_read(f, min(n, 1 << 20)))


def _octal(field_: bytes) -> int:
    if field_[:1] and field_[0] & 0x80:  # base-256 (GNU, large sizes)
        return int.from_bytes(field_[1:], "big")
    field_ = field_.split(b"\0", 1)[0].strip()
    try:
        return int(field_, 8) if field_ else 0
    except ValueError:
        raise TarError(f"bad number field {field_[:12]!r}") from None


def tar_members(f) -> Iterator[TarMember]:
    """Every member of the tar stream `f`, in order."""
    seekable = bool(getattr(f, "seekable", lambda: False)())
    long_name = None
    pos = 0
    while True:
        block = f.read(BLOCK)
        if len(block) != BLOCK:  # every writer ends a tar with zero blocks: without them it was cut
            raise TarError("cut short (no end-of-archive marker)" if not block else "truncated header")
        pos += BLOCK
        if block == _ZEROS:
            return
        if _octal(block[148:156]) != sum(block) - sum(block[148:156]) + 256:
            raise TarError("bad header checksum")
        size, kind = _octal(block[124:136]), block[156:157]
        name = block[:100].split(b"\0", 1)[0]
        prefix = block[345:500].split(b"\0", 1)[0] if block[257:262] == b"ustar" else b""
        name = (prefix + b"/" + name if prefix else name).decode("utf-8", "replace")
        padded = -(-size // BLOCK) * BLOCK
        if kind in (b"L", b"x"):
            meta = _read(f, padded)[:size]
            pos += padded
            if kind == b"L":
                long_name = meta.split(b"\0", 1)[0].decode("utf-8", "replace")
            else:
                for rec in meta.decode("utf-8", "replace").splitlines():
                    _, _, kv = rec.partition(" ")
                    if kv.startswith("path="):
                        long_name = kv[5:]
            continue
        if long_name is not None:
            name, long_name = long_name, None
        done = []

        def read(size=size, padded=padded):
            done.append(True)
            data = _read(f, size)
            _skip(f, padded - size, seekable)
            return data

        yield TarMember(name, pos, size, kind in (b"0", b"\0", b"7"), read)
        if not done:
            _skip(f, padded, seekable)
        pos += padded


def split_name(name: str) -> tuple[str | None, str | None]:
    """(key, extension) as webdataset's base_plus_ext splits a member name ("dir/k.img1.jpg" ->
    "dir/k", "img1.jpg"); (None, None) when the base name has no extension."""
    base = name.rfind("/") + 1
    dot = name.find(".", base)
    return (name[:dot], name[dot + 1:]) if dot > base else (None, None)


def tar_samples(stream, start: int = 0, stop: int | None = None) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {ext: bytes}) for samples start..stop-1 of a tar; earlier samples' data is skipped."""
    key, parts, index = None, None, -1
    for m in tar_members(stream):
        k, ext = split_name(m.name) if m.is_file else (None, None)
        if k is None:
            continue
        if k != key:
            if parts is not None:
                yield key, parts
            key, index = k, index + 1
            if stop is not None and index >= stop:
                return
            parts = {} if index >= start else None
        if parts is not None:
            parts[ext.lower()] = m.read()
    if parts is not None:
        yield key, parts


def read_shard(path: str | os.PathLike) -> list[tuple[str, dict[str, bytes]]]:
    """All samples of a shard, in order (for tools and tests; training streams through the loader)."""
    try:
        with storage.open_read(path) as f:
            return list(tar_samples(f))
    except (TarError, OSError) as e:
        raise DatagenError(f"{path}: unreadable shard: {e}") from e
