"""Addressing: what is local, what is a URL (fsspec), how paths join; the filesystem behind a URL."""
from __future__ import annotations

import os
import posixpath
from pathlib import Path

from datagen import DatagenError


def is_url(path: str | os.PathLike) -> bool:
    """True for a URL handled by fsspec; plain paths and file:// URLs are local."""
    s = os.fspath(path)
    return "://" in s and not s.startswith("file://")


def local_path(path: str | os.PathLike) -> Path:
    """The local path of a plain path or file:// URL."""
    s = os.fspath(path)
    return Path(s[len("file://"):] if s.startswith("file://") else s)


def filesystem(path: str | os.PathLike):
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


def reason(e: BaseException) -> str:
    """The short why of an I/O error, for one-line messages."""
    return getattr(e, "strerror", None) or str(e) or type(e).__name__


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
    return str(Path(local_path(base), *parts))


def is_http(path: str | os.PathLike) -> bool:
    """An http(s) URL: streamed by open_stream, and cannot be listed."""
    s = os.fspath(path)
    return "://" in s and s.split("://", 1)[0].lower() in ("http", "https")


def check_output_path(value: str | os.PathLike | None, option: str) -> str:
    """A path given for a command-line option, refused when empty or only whitespace (it would mean
    the current folder). Returns it unchanged; usable for input options too."""
    s = "" if value is None else os.fspath(value)
    if not s.strip():
        raise DatagenError(f"{option} {s!r}: an empty path is not allowed (use . for the current folder)")
    return s
