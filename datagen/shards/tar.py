"""The one tar writer and the one tar reader of WebDataset shards.

A sample is a key (no dots or slashes) and members {extension: bytes}; the tar holds `<key>.<ext>`.
The writer builds USTAR headers directly (mode 644, no owner, mtime 0; a name over 100 characters or
not ASCII gets a pax extended header first: the same samples give the same bytes, exactly what Python's
tarfile writes in its PAX format) and hands the pieces to one gathered write; tarfile's addfile costs
~10x more per member. The reader walks headers without tarfile (~90 us a header there),
seeking over data it is not asked for; it reads what webdataset shards hold (ustar, GNU long names, pax
paths) and raises TarError on anything cut short or damaged; tar_samples never merges members that do
not form whole samples.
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
_PAX_NAME = b"././@PaxHeader"  # what tarfile (and star) call a pax extended header


def _header(name: bytes, size: int, kind: bytes = b"0", mode: bytes = b"0000644\0") -> bytes:
    h = bytearray(_HEADER)
    h[0:len(name)] = name
    sz = b"%011o\0" % size
    h[124:136] = sz
    check = _HEADER_SUM + sum(name) + sum(sz)  # the template's sum, its checksum field as spaces
    if kind != b"0" or mode != b"0000644\0":
        h[100:108], h[156:157] = mode, kind
        check += sum(mode) - sum(_HEADER[100:108]) + kind[0] - _HEADER[156]
    h[148:156] = b"%06o\0 " % check
    return bytes(h)


def _pax_record(key: str, value: str) -> bytes:
    """One pax record, "<length> key=value\n", its length counting its own digits."""
    body = f" {key}={value}\n".encode("utf-8")
    n = len(body)
    while len(str(n)) + len(body) != n:
        n = len(str(n)) + len(body)
    return str(n).encode() + body


def ustar_header(name: str, size: int) -> bytes:
    """The header(s) of one member: a plain USTAR header, preceded by a pax extended header holding
    the whole name when it is longer than 100 bytes or not ASCII (as tarfile's PAX format writes it;
    GNU tar, tarfile and webdataset read it)."""
    if size >= 8 ** 11:
        raise ValueError(f"member {name!r} needs a large-file header")
    n = name.encode("utf-8")
    if len(name) <= 100 and n.isascii():
        return _header(n, size)
    rec = _pax_record("path", name)
    pax = _header(_PAX_NAME, len(rec), b"x", b"0000000\0") + rec + bytes(-len(rec) % BLOCK)
    return pax + _header(name.encode("ascii", "replace")[:100], size)


def tar_pieces(samples: list[tuple[str, dict[str, bytes]]]) -> tuple[list, int, dict[str, dict[str, Member]]]:
    """The tar as a list of buffers (headers, data, padding, end), its size, and each member's place.
    A key may not hold '.' or '/' (WebDataset's rule) and each member name must be usable as a file
    name (storage.check_name: what a `tar -x` of the shard creates)."""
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
            name = storage.check_name(f"{key}.{ext}", "tar member", "shard")
            head = ustar_header(name, size)
            pieces.append(head)
            pieces.append(data)
            members[key][ext] = Member(name, total + len(head), size)
            pad = -size % BLOCK
            if pad:
                pieces.append(_ZEROS[:pad])
            total += len(head) + size + pad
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


class Sample(NamedTuple):
    key: str
    parts: dict  # {extension (lower case): bytes, or the member's size when not read}
    problem: str | None  # why these members are not one whole sample, or None


def tar_samples(stream, start: int = 0, stop: int | None = None, read: bool = True) -> Iterator[Sample]:
    """Samples start..stop-1 of a tar (earlier samples' data is skipped; `read=False` skips every
    member's data and gives sizes).

    A sample is a run of consecutive members with one key. Members that do not form whole samples
    are never merged: a run whose key already had a run (its members interleaved with another
    key's) or that holds an extension twice is yielded with a `problem`, so a reader counts it as
    bad instead of pairing one sample's labels with another's image. (Which members a sample needs
    is the reader's business: loader.sources.missing_members.)"""
    key, parts, problem, index, seen = None, None, None, -1, set()
    for m in tar_members(stream):
        k, ext = split_name(m.name) if m.is_file else (None, None)
        if k is None:
            continue
        if k != key:
            if parts is not None:
                yield Sample(key, parts, problem)
            key, index, problem = k, index + 1, None
            if k in seen:
                problem = f"members of {k} are not together (interleaved with another sample's)"
            seen.add(k)
            if stop is not None and index >= stop:
                return
            parts = {} if index >= start else None
        if parts is not None:
            ext = ext.lower()
            if ext in parts:
                problem = problem or f"{k}.{ext} appears twice"
            parts[ext] = m.read() if read else m.size
    if parts is not None:
        yield Sample(key, parts, problem)


def read_shard(path: str | os.PathLike) -> list[tuple[str, dict[str, bytes]]]:
    """All samples of a shard, in order (for tools and tests; training streams through the loader).
    Members that do not form whole samples are a DatagenError naming the sample."""
    try:
        with storage.open_read(path) as f:
            samples = list(tar_samples(f))
    except (TarError, OSError) as e:
        raise DatagenError(f"{path}: unreadable shard: {e}") from e
    bad = next((s for s in samples if s.problem), None)
    if bad is not None:
        raise DatagenError(f"{path}: damaged shard: {bad.problem}")
    return [(s.key, s.parts) for s in samples]
