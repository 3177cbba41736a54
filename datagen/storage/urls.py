"""Addressing: what is local, what is a URL (fsspec), how paths join; the filesystem behind a URL."""
from __future__ import annotations

import os
import posixpath
import re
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


NAME_MAX = 255  # bytes in one file name on common file systems (ext4, xfs, APFS)
_SEPARATOR = re.compile(r"[/\\]")
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


def name_problem(name) -> str | None:
    """Why `name` cannot be one path component of a file datagen reads or writes, or None: it must be
    a non-empty string, not '.' or '..', without '/', '\\' or control characters (NUL included),
    at most NAME_MAX bytes in UTF-8."""
    if not isinstance(name, str):
        return f"a {type(name).__name__}, not a string"
    if name in ("", ".", ".."):
        return "empty" if not name else "a reference to a folder"
    if _SEPARATOR.search(name):
        return "holds a path separator"
    if _CONTROL.search(name):
        return "holds a control character"
    if len(name) > NAME_MAX // 4 and len(name.encode("utf-8", "surrogatepass")) > NAME_MAX:
        return f"longer than {NAME_MAX} bytes"
    return None


def check_name(name, what: str, where: str) -> str:
    """`name` (an id from a manifest, catalog or option) as one path component, or a DatagenError
    naming the file it came from: the one check every id that becomes a file or folder name passes."""
    why = name_problem(name)
    if why:
        raise DatagenError(f"{where}: {what} {name!r} cannot be a file name ({why})")
    return name


def relpath_problem(rel) -> str | None:
    """Why `rel`, a path relative to a dataset folder read from a manifest (a shard's
    `views/views-000001.tar`), could leave or miss the folder, or None: it must be '/'-separated
    components that each pass name_problem."""
    if not isinstance(rel, str) or not rel:
        return f"a {type(rel).__name__}, not a path" if not isinstance(rel, str) else "empty"
    for part in rel.split("/"):
        why = name_problem(part)
        if why:
            return f"component {part!r}: {why}"
    return None


def check_relpath(rel, what: str, where: str) -> str:
    """`rel` (relpath_problem's), or a DatagenError naming the file it came from."""
    why = relpath_problem(rel)
    if why:
        raise DatagenError(f"{where}: {what} {rel!r} is not a path inside the dataset folder ({why})")
    return rel


def local_folder(value: str | os.PathLike, option: str, command: str) -> Path:
    """A command's local path argument (plain or file://) as a Path; other URLs are refused with
    one line (`command` reads and writes local files only)."""
    s = check_output_path(value, option)
    if is_url(s):
        raise DatagenError(f"{option} {s}: datagen {command} works on local folders (a path or file://), "
                           "not URLs")
    return local_path(s)


def check_output_path(value: str | os.PathLike | None, option: str) -> str:
    """A path given for a command-line option, refused when empty or only whitespace (it would mean
    the current folder). Returns it unchanged; usable for input options too."""
    s = "" if value is None else os.fspath(value)
    if not s.strip():
        raise DatagenError(f"{option} {s!r}: an empty path is not allowed (use . for the current folder)")
    return s
