"""UrlPath: a URL that behaves enough like pathlib.Path for the stages; path() picks one or the other."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

from datagen.storage.files import exists, listdir, makedirs, read_bytes, remove, size
from datagen.storage.urls import filesystem, is_url, join, local_path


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
        fs, p = filesystem(self._url)
        fs.invalidate_cache(p)
        return bool(fs.isdir(p))

    def is_file(self) -> bool:
        fs, p = filesystem(self._url)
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
    return Path(local_path(base), *parts)
