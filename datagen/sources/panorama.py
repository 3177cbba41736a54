"""Panorama decoding: bytes or a path to a validated BGR uint8 equirectangular image.

Checks happen on the header first (size, 2:1, width limit) so a huge or malformed file fails
before it is decoded, and truncation is detected explicitly: OpenCV decodes a truncated JPEG
with grey fill and only a warning on stderr.
"""
from __future__ import annotations

import math
import struct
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


def _header(data: bytes):
    """(kind, (width, height) or None, complete) from the container's header."""
    if data[:3] == b"\xff\xd8\xff":
        hw = jpeg_size(data)
        return "jpeg", hw and hw[::-1], _jpeg_complete(data)
    if data[:8] == _PNG_SIG:
        size = struct.unpack(">II", data[16:24]) if len(data) >= 24 and data[12:16] == b"IHDR" else None
        return "png", size, data.rstrip(b"\x00").endswith(b"IEND\xaeB`\x82")
    return "other", None, True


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
        try:
            data = storage.read_bytes(source) if storage.is_url(source) else Path(source).read_bytes()
        except OSError as e:
            raise DatagenError(f"{label}: cannot read panorama ({e.strerror or e})") from None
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
    if width > MAX_WIDTH:
        raise DatagenError(f"{label}: panorama wider than {MAX_WIDTH} px ({width}x{height})")
