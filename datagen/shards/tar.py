"""WebDataset shard writing: deterministic tar bytes, member offsets, a checksum per shard.

A sample is a key (no dots) and members {extension: bytes}; the tar holds `<key>.<ext>`.
Headers carry no time, owner or mode from the machine, so the same samples give the same bytes.
"""
from __future__ import annotations

import hashlib
import io
import os
import tarfile
from dataclasses import dataclass, field

from datagen import DatagenError
from datagen.storage import atomic_write, open_read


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


def _tarinfo(name: str, size: int) -> tarfile.TarInfo:
    ti = tarfile.TarInfo(name)
    ti.size, ti.mtime, ti.mode, ti.uid, ti.gid, ti.uname, ti.gname = size, 0, 0o644, 0, 0, "", ""
    return ti


def tar_bytes(samples: list[tuple[str, dict[str, bytes]]]) -> tuple[bytes, dict[str, dict[str, Member]]]:
    """The bytes of a tar of `samples`, and where each member's data starts."""
    buf = io.BytesIO()
    members: dict[str, dict[str, Member]] = {}
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for key, parts in samples:
            if "." in key or "/" in key:
                raise ValueError(f"sample key {key!r} must not contain '.' or '/'")
            if key in members:
                raise ValueError(f"duplicate sample key {key!r}")
            members[key] = {}
            for ext, data in parts.items():
                name = f"{key}.{ext}"
                ti = _tarinfo(name, len(data))
                start = tar.offset
                tar.addfile(ti, io.BytesIO(data))
                # addfile does not set offset_data (only reading does): data follows the header,
                # and the member ends padded to a 512-byte block.
                data_at = tar.offset - -(-len(data) // tarfile.BLOCKSIZE) * tarfile.BLOCKSIZE
                assert data_at > start
                members[key][ext] = Member(name, data_at, len(data))
    return buf.getvalue(), members


def write_shard(path: str | os.PathLike, samples: list[tuple[str, dict[str, bytes]]]) -> ShardInfo:
    """Write one shard atomically (temporary name, then rename)."""
    data, members = tar_bytes(samples)
    with atomic_write(path) as f:
        f.write(data)
    return ShardInfo(str(path), len(samples), len(data), hashlib.sha256(data).hexdigest(), members)


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    try:
        with open_read(path) as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    except OSError as e:
        raise DatagenError(f"{path}: cannot read: {e.strerror or e}") from e
    return h.hexdigest()


def shard_name(prefix: str, index: int) -> str:
    return f"{prefix}-{index:06d}.tar"


def read_shard(path: str | os.PathLike) -> list[tuple[str, dict[str, bytes]]]:
    """All samples of a shard, in order (for tests and tools; training streams through the loader)."""
    out: dict[str, dict[str, bytes]] = {}
    try:
        with open_read(path) as f, tarfile.open(fileobj=f, mode="r:") as tar:
            for ti in tar:
                if not ti.isfile():
                    continue
                key, _, ext = ti.name.partition(".")
                out.setdefault(key, {})[ext] = tar.extractfile(ti).read()
    except (tarfile.TarError, OSError) as e:
        raise DatagenError(f"{path}: unreadable shard: {e}") from e
    return list(out.items())
