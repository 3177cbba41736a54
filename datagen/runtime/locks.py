"""One writer per output folder: `@locks_output("out", command="render")` or `with output_lock(...)`.

Two runs writing the same folder at once would leave it mixed (one run's dataset.json over the
other's shards), so every command that writes a dataset folder holds its lock, and a second
writer stops at once with one line naming the holder (pid@host, command, since when).

Locally the lock is FOLDER/.datagen.lock (storage.LOCK_NAME) under flock: the kernel releases it
when its holder dies, so a killed run's lock is simply taken over. On object storage it is an
object created conditionally (If-None-Match); a lock object older than STALE_LOCK_HOURS, or held
by a dead process of this host, is taken over with a warning. The lock is removed when the
command ends, so it never shows in a finished dataset.
"""
from __future__ import annotations

import contextlib
import contextvars
import datetime
import errno
import fcntl
import functools
import inspect
import json
import os
import socket
import time
import uuid
import warnings
from pathlib import Path
from typing import Iterator

from datagen import DatagenError, storage
from datagen.storage import LOCK_NAME

_WORK_FOLDERS: contextvars.ContextVar = contextvars.ContextVar("work_folders", default=None)
STALE_LOCK_HOURS = 24  # object storage only: no kernel there tells a live holder from a dead one
_NO_FLOCK = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS}  # the file system has no flock


def locks_output(param: str, *, command: str, option: str):
    """Decorator: the function runs holding output_lock on its argument named `param` (`option` on the
    command line, for messages)."""
    def wrap(fn):
        signature = inspect.signature(fn)

        @functools.wraps(fn)  # keeps the signature for inspect (presets read it)
        def locked(*args, **kwargs):
            with output_lock(signature.bind(*args, **kwargs).arguments[param], command=command, option=option):
                return fn(*args, **kwargs)
        return locked
    return wrap


@contextlib.contextmanager
def output_lock(folder: str | os.PathLike, *, command: str, option: str = "output folder") -> Iterator[None]:
    """Hold the exclusive write lock of `folder` (created if missing) for the block.

    When the block ends in an exception (Ctrl-C included) the temporaries of workers stopped
    mid-write are removed, so the folder holds only complete files; a rerun resumes from them.
    """
    storage.check_output_path(folder, option)
    holder = {"pid": os.getpid(), "host": socket.gethostname(), "command": command,
              "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "token": uuid.uuid4().hex}
    with (_remote_lock if storage.is_url(folder) else _local_lock)(folder, holder):
        yield


def describe(holder: dict | None) -> str:
    if not isinstance(holder, dict) or "pid" not in holder:
        return "another process"
    return (f"datagen {holder.get('command', '?')} (pid {holder['pid']}@{holder.get('host', '?')}, "
            f"since {holder.get('started', '?')})")


def _busy(folder, holder: dict | None, hint: str = "") -> DatagenError:
    return DatagenError(f"{os.fspath(folder)}: in use by {describe(holder)}; wait for it to end "
                        f"or choose another output folder{hint}")


def _parse(data: bytes) -> dict | None:
    try:
        holder = json.loads(data.decode("utf-8"))
    except ValueError:  # empty (its holder has not written it yet) or not ours
        return None
    return holder if isinstance(holder, dict) else None


def _why(e: OSError) -> str:
    return e.strerror or str(e) or type(e).__name__


# ---- a local folder -------------------------------------------------------------------------------

@contextlib.contextmanager
def _local_lock(folder, holder: dict):
    folder = Path(storage.path(folder)).expanduser()
    if folder.exists() and not folder.is_dir():
        raise DatagenError(f"{folder}: exists and is not a folder")
    created = next((p for p in reversed([folder, *folder.parents]) if not p.exists()), None)
    storage.makedirs(folder)
    path = folder / LOCK_NAME
    fd = None
    extra: list = []
    token = _WORK_FOLDERS.set(extra)
    try:
        fd = _flock(path)
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(holder).encode("utf-8"), 0)
        except OSError as e:  # a full disk, a quota
            raise DatagenError(f"{path}: cannot write the lock file: {_why(e)}") from e
        try:
            yield
        except BaseException:
            for f in (folder, *extra):  # workers stopped mid-write left them
                _remove_temporaries_under(f)
            raise
    finally:
        _WORK_FOLDERS.reset(token)
        if fd is not None:
            with contextlib.suppress(OSError):
                os.unlink(path)  # before the lock is released: see _flock
            os.close(fd)
        if created is not None:  # a run that failed at once leaves no empty folders behind
            for p in [folder, *folder.parents]:
                with contextlib.suppress(OSError):
                    p.rmdir()
                if p == created:
                    break


HOLDER_WAITS = 50  # 10 ms reads of a locked, still empty lock file before it is "another process"


def _flock(path: Path) -> int:
    """An open descriptor of `path` holding its exclusive flock; DatagenError naming the holder."""
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o666)  # never write through a link
        except OSError as e:
            if e.errno == errno.ELOOP:
                raise DatagenError(f"{path}: is a symbolic link; remove it (datagen writes only files it "
                                   "made)") from e
            raise DatagenError(f"{path}: cannot create the lock file: {_why(e)}") from e
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _parse(os.pread(fd, 4096, 0))
            for _ in range(HOLDER_WAITS):  # a holder writes itself just after it locks: give it that moment
                if holder is not None:
                    break
                time.sleep(0.01)
                holder = _parse(os.pread(fd, 4096, 0))
            os.close(fd)
            raise _busy(path.parent, holder) from None
        except OSError as e:
            if e.errno not in _NO_FLOCK:
                os.close(fd)
                raise DatagenError(f"{path}: cannot lock: {_why(e)}") from e
            # Refusing would make such a folder (some FUSE mounts) unusable: write, but say so.
            warnings.warn(f"{path}: this file system cannot lock files ({_why(e)}); two runs writing "
                          "this folder at once would mix their data", RuntimeWarning, stacklevel=5)
            return fd
        # A holder unlinks the file before it unlocks it: had we opened it just before that, we
        # would hold the lock of a file no one else can see. Then lock the new one.
        with contextlib.suppress(FileNotFoundError):
            st, now = os.fstat(fd), os.stat(path)
            if (st.st_dev, st.st_ino) == (now.st_dev, now.st_ino):
                return fd
        os.close(fd)


def also_clean(folder: str | os.PathLike) -> None:
    """Within an output lock's block: when it fails, remove temporaries under `folder` too (a work
    folder outside the output folder, reached through a link that os.walk does not follow)."""
    extra = _WORK_FOLDERS.get()
    if extra is not None and not storage.is_url(folder):
        extra.append(Path(folder))


def _remove_temporaries_under(folder: Path) -> None:
    for root, _, names in os.walk(folder):  # links are not followed
        for n in names:
            if storage.is_temporary(n):
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(root, n))


# ---- object storage -------------------------------------------------------------------------------

@contextlib.contextmanager
def _remote_lock(folder, holder: dict):
    url = storage.join(folder, LOCK_NAME)
    hint = f" (if nothing runs there, remove {url})"
    for _ in range(3):
        try:
            storage.create_exclusive(url, json.dumps(holder).encode("utf-8"))
        except FileExistsError:
            other = _read_remote(url)
            if other is None:  # released meanwhile
                continue
            why = stale(other)
            if not why:
                raise _busy(folder, other, hint) from None
            warnings.warn(f"{url}: taking over the lock of {describe(other)}: {why}", RuntimeWarning,
                          stacklevel=4)
            if _read_remote(url) == other:  # not taken over by another run meanwhile
                storage.remove(url)
            continue
        now = _read_remote(url)  # catches a lost race on a store without conditional creates
        if (now or {}).get("token") != holder["token"]:
            raise _busy(folder, now, hint)
        break
    else:
        raise DatagenError(f"{url}: cannot take the lock: it keeps changing hands")
    try:
        yield
    finally:
        with contextlib.suppress(DatagenError):
            if (_read_remote(url) or {}).get("token") == holder["token"]:
                storage.remove(url)


def _read_remote(url: str) -> dict | None:
    """The holder recorded in a lock object: None when there is none, {} when unreadable."""
    try:
        return (_parse(storage.read_bytes(url)) or {}) if storage.exists(url) else None
    except DatagenError:  # removed between the two calls
        return None


def stale(holder: dict) -> str | None:
    """Why a lock object may be taken over, or None while its holder may still be writing."""
    try:
        started = datetime.datetime.fromisoformat(holder["started"])
        age_h = (datetime.datetime.now(datetime.timezone.utc) - started).total_seconds() / 3600
    except (KeyError, TypeError, ValueError):
        return None  # unreadable: never deleted unasked
    if age_h > STALE_LOCK_HOURS:
        return f"taken {age_h:.0f} h ago, more than {STALE_LOCK_HOURS} h"
    if holder.get("host") == socket.gethostname() and not _alive(holder.get("pid")):
        return f"its process {holder.get('pid')} is gone"
    return None


def _alive(pid) -> bool:
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return True  # unknown: it may still run
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: another user's live process
        return True
    return True
