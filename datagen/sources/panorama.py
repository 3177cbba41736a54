"""Panorama decoding: bytes or a path to a validated BGR uint8 equirectangular image.

Checks happen on the header first (type, size, 2:1, width limits) so a huge or malformed file
fails before it is decoded -- `probe_panorama` runs them on the first bytes of a file alone, so a
stage can check every panorama before it writes anything. Truncation and corrupt entropy-coded
data are detected explicitly: OpenCV decodes either with grey fill or garbage, and libjpeg only
prints "Corrupt JPEG data: ..." on the C stderr, which `read_panorama` captures and turns into
an error (libjpeg cannot see every corruption: one that leaves a decodable stream ending on the
end marker passes).
"""
from __future__ import annotations

import hashlib
import math
import os
import struct
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from datagen import DatagenError, storage

MAX_WIDTH = 16384
_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2,
            4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}
# JPEG start-of-frame markers (baseline, extended, progressive, lossless, ...), not DHT/JPG/DAC.
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
HEADER_BYTES = 1 << 16  # enough for a JPEG's frame header behind the usual EXIF/ICC segments
MIN_HEIGHT = 2          # the sampler's padding needs two rows
# libjpeg warnings (jerror.h) that mean the image data is damaged; other text on stderr passes through
_CORRUPT = (b"Corrupt JPEG data", b"Premature end of JPEG file", b"Invalid SOS parameters",
            b"Inconsistent progression sequence", b"Huffman code size table overflow")


def needed_width(width: int, fov_deg: float) -> int:
    """Panorama width whose pixel pitch matches a crop's: W = width * 360 / fov (rounded up, even)."""
    w = math.ceil(width * 360.0 / float(fov_deg) - 1e-9)
    return w + (w & 1)


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from a JPEG's frame header (a walk over the segments before it); None when
    `data` is not a JPEG or the stream ends before the header."""
    if data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    while i + 9 <= n:
        if data[i] != 0xFF:
            return None
        m = data[i + 1]
        if m == 0xFF:  # fill byte
            i += 1
        elif m in _SOF:
            return int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
        elif 0xD0 <= m <= 0xD8 or m == 0x01:  # markers without a length
            i += 2
        else:
            i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    return None


def _jpeg_complete(data: bytes) -> bool:
    """An EOI marker after the last start-of-scan (entropy-coded data cannot contain FF D9)."""
    if data[-2:] == b"\xff\xd9":  # the usual case, without a scan
        return True
    sos = data.rfind(b"\xff\xda")
    return sos >= 0 and data.find(b"\xff\xd9", sos) >= 0


def _header(data: bytes, tail: bytes | None = None):
    """(kind, (width, height) or None, complete) from the container's header and its end (`tail`:
    the file's last bytes, default all of `data`)."""
    tail = data if tail is None else tail
    if data[:3] == b"\xff\xd8\xff":
        hw = jpeg_size(data)
        return "jpeg", hw and hw[::-1], _jpeg_complete(tail)
    if data[:8] == _PNG_SIG:
        size = struct.unpack(">II", data[16:24]) if len(data) >= 24 and data[12:16] == b"IHDR" else None
        return "png", size, tail.rstrip(b"\x00").endswith(b"IEND\xaeB`\x82")
    return "other", None, True


@dataclass(frozen=True)
class PanoramaHeader:
    kind: str    # "jpeg" or "png"
    width: int
    height: int


def read_file(path, *, name: str | None = None) -> bytes:
    """A panorama file's bytes (local path or URL); DatagenError naming the file when unreadable."""
    try:
        return storage.read_bytes(path) if storage.is_url(path) else Path(path).read_bytes()
    except OSError as e:
        raise DatagenError(f"{name or path}: cannot read panorama ({e.strerror or e})") from None


def content_sha256(data: bytes) -> str:
    """The content fingerprint of a panorama file (what a rerun compares)."""
    return hashlib.sha256(data).hexdigest()


def _read_ends(path, n: int, tail: int) -> tuple[bytes, bytes, bool]:
    """(first n bytes, last `tail` bytes, whether that is the whole file) of a file or object."""
    try:
        if storage.is_url(path):
            size = storage.size(path)
            if size <= n + tail:
                data = storage.read_bytes(path)
                return data, data, True
            return storage.read_range(path, 0, n), storage.read_range(path, size - tail, tail), False
        with open(path, "rb") as f:
            head = f.read(n + tail)
            if len(head) < n + tail:
                return head, head, True
            f.seek(-tail, os.SEEK_END)
            return head[:n], f.read(tail), False
    except OSError as e:
        raise DatagenError(f"{path}: cannot read panorama ({e.strerror or e})") from None


def probe_panorama(source, *, name: str | None = None) -> PanoramaHeader:
    """Type and size of a panorama checked as `read_panorama` checks them, end marker included,
    without decoding: from the first HEADER_BYTES and the last 4 KB of a file (all of it only
    when a JPEG's frame header sits further in, or its end needs a closer look)."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        data, label = bytes(source), name or "<bytes>"
        tail = data
    else:
        label = name or str(source)
        data, tail, whole = _read_ends(source, HEADER_BYTES, 4096)
        kind, size, complete = _header(data, tail)
        if not whole and kind != "other" and (size is None or not complete):
            data = tail = read_file(source, name=label)
    if not data:
        raise DatagenError(f"{label}: empty file")
    kind, size, complete = _header(data, tail)
    if kind == "other":
        raise DatagenError(f"{label}: not a readable image (neither JPEG nor PNG)")
    if size is None:
        raise DatagenError(f"{label}: not a readable image (no {kind.upper()} size header)")
    if not complete:
        raise DatagenError(f"{label}: truncated {kind.upper()} (no end marker)")
    _check_size(label, *size)
    return PanoramaHeader(kind, *size)


def check_resolution(label: str, width: int, height: int, size: int, fov_deg: float) -> None:
    """Refuse a panorama under a quarter of the width whose pixels match `size`-px crops at `fov_deg`
    (its crops would be blurred over 4+ pixels: almost surely the wrong file or a thumbnail)."""
    need = needed_width(size, fov_deg)
    if width * 4 < need:
        raise DatagenError(f"{label}: panorama {width}x{height} is too small for {size}x{size} crops at fov "
                           f"{fov_deg:g} (needs >= {-(-need // 4)} px wide, {need} for full detail); "
                           f"--allow-small renders it anyway")


_capture_lock = threading.Lock()
_capture_fd: list[int] = []  # one reusable in-memory file per process


def _capture_target() -> int:
    if not _capture_fd:
        try:
            _capture_fd.append(os.memfd_create("datagen-stderr", os.MFD_CLOEXEC))
        except (AttributeError, OSError):  # not Linux
            import tempfile
            f = tempfile.TemporaryFile()
            _capture_fd.append(os.dup(f.fileno()))
            f.close()
    return _capture_fd[0]


def decode_capturing_stderr(buf: np.ndarray, flags: int) -> tuple[np.ndarray | None, bytes]:
    """cv2.imdecode with the C-level stderr (fd 2) caught: libjpeg reports damaged data there and
    decodes on. Other output written to fd 2 meanwhile (another thread's) is passed on afterwards."""
    with _capture_lock:
        try:
            sys.stderr.flush()  # Python-buffered text belongs before the window
        except (AttributeError, ValueError):
            pass
        cap = _capture_target()
        os.lseek(cap, 0, os.SEEK_SET)
        os.ftruncate(cap, 0)
        try:
            saved = os.dup(2)
        except OSError:  # fd 2 closed: capture anyway, close it again afterwards
            saved = None
        os.dup2(cap, 2)
        try:
            img = cv2.imdecode(buf, flags)
        finally:
            if saved is None:
                os.close(2)
            else:
                os.dup2(saved, 2)
                os.close(saved)
        n = os.lseek(cap, 0, os.SEEK_END)
        text = os.pread(cap, n, 0) if n else b""
    return img, text


def _corrupt_warning(text: bytes) -> str | None:
    """The first libjpeg damaged-data warning in captured stderr; the rest goes on to stderr."""
    found, rest = None, []
    for line in text.splitlines(keepends=True):
        if found is None and line.lstrip().startswith(_CORRUPT):
            found = line.strip().decode("utf-8", "replace")
        else:
            rest.append(line)
    if rest:
        try:
            os.write(2, b"".join(rest))
        except OSError:
            pass
    return found


def read_panorama(source, *, name: str | None = None, min_width: int | None = None) -> np.ndarray:
    """Decode and validate an equirectangular panorama; BGR uint8 (H, W, 3) with W == 2 H.

    source: a path or the encoded bytes; name: how errors refer to it (default: the path).
    min_width: decode at 1/2, 1/4 or 1/8 size (libjpeg DCT scaling) while the result stays at
    least this wide -- a huge panorama is then decoded only as finely as the crops need.
    """
    if isinstance(source, (bytes, bytearray, memoryview)):
        data, label = bytes(source), name or "<bytes>"
    else:
        label = name or str(source)
        data = read_file(source, name=label)
    if not data:
        raise DatagenError(f"{label}: empty file")
    kind, size, complete = _header(data)
    if not complete:
        raise DatagenError(f"{label}: truncated {kind.upper()} (no end marker)")
    if size is not None:
        _check_size(label, *size)
    factor = 1
    if min_width and size is not None:
        while factor < 8 and size[0] // (2 * factor) >= min_width:
            factor *= 2
    # libjpeg scales in the DCT (a proper reduction); OpenCV would shrink other formats with
    # plain bilinear resizing, which aliases, so those are area-averaged here instead
    dct = kind == "jpeg"
    # an EXIF orientation would turn the panorama on its side: equirectangular images are never rotated
    flags = _REDUCED[factor if dct else 1] | cv2.IMREAD_IGNORE_ORIENTATION
    if dct:
        img, text = decode_capturing_stderr(np.frombuffer(data, np.uint8), flags)
        warning = _corrupt_warning(text) if text else None
        if warning:
            raise DatagenError(f"{label}: damaged image data (libjpeg: {warning})")
    else:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None or img.size == 0:
        raise DatagenError(f"{label}: not a readable image")
    if size is None or factor == 1:
        _check_size(label, img.shape[1], img.shape[0])
    if factor > 1 and (not dct or img.shape[1] != 2 * img.shape[0]):
        # (DCT scaling rounds each side up: keep the 2:1 grid exact)
        w = max(2, int(round(size[0] / factor)))
        w += w & 1
        img = cv2.resize(img, (w, w // 2), interpolation=cv2.INTER_AREA)
    return img


def _check_size(label: str, width: int, height: int) -> None:
    if width <= 0 or height <= 0:
        raise DatagenError(f"{label}: empty image ({width}x{height})")
    if width != 2 * height:
        raise DatagenError(f"{label}: not a 2:1 equirectangular panorama ({width}x{height})")
    if height < MIN_HEIGHT:
        raise DatagenError(f"{label}: panorama {width}x{height} is too small to sample "
                           f"(at least {2 * MIN_HEIGHT}x{MIN_HEIGHT})")
    if width > MAX_WIDTH:
        raise DatagenError(f"{label}: panorama wider than {MAX_WIDTH} px ({width}x{height})")
