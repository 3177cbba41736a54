"""Panorama decoding: validation errors name the file and the reason; reduced-size decode."""
from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from datagen import DatagenError
from datagen.sources.panorama import MAX_WIDTH, needed_width, read_panorama

from conftest import sample_panorama as sample_file


def jpeg(img: np.ndarray, quality: int = 90) -> bytes:
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


def gradient(w: int, h: int) -> np.ndarray:
    x = np.linspace(0, 255, w, dtype=np.float32)[None, :, None]
    y = np.linspace(0, 255, h, dtype=np.float32)[:, None, None]
    return np.broadcast_to(np.concatenate([x + 0 * y, y + 0 * x, (x + y) / 2], axis=2), (h, w, 3)).astype(np.uint8)


def test_reads_path_and_bytes_alike():
    path = sample_file()
    a = read_panorama(path)
    b = read_panorama(path.read_bytes())
    assert a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3 and a.shape[1] == 2 * a.shape[0]
    assert np.array_equal(a, b)


def test_not_an_image(tmp_path):
    p = tmp_path / "notes.jpg"
    p.write_text("this is not a picture\n")
    with pytest.raises(DatagenError, match=r"notes\.jpg.*not a readable image"):
        read_panorama(p)
    with pytest.raises(DatagenError, match=r"blob.*not a readable image"):
        read_panorama(b"\x00\x01garbage", name="blob")


def test_corrupt_jpeg_body_is_not_readable(tmp_path):
    data = bytearray(jpeg(gradient(64, 32)))
    data[2:40] = b"\x00" * 38  # header destroyed, end marker intact
    p = tmp_path / "corrupt.jpg"
    p.write_bytes(bytes(data))
    with pytest.raises(DatagenError, match=r"corrupt\.jpg"):
        read_panorama(p)


@pytest.mark.parametrize("keep", [0.3, 0.6, 0.95])
def test_truncated_jpeg(tmp_path, keep):
    data = jpeg(gradient(256, 128))
    p = tmp_path / "cut.jpg"
    p.write_bytes(data[: int(len(data) * keep)])
    # (OpenCV 4 decodes this grey-filled with only a warning, OpenCV 5 refuses it: the check is ours)
    with pytest.raises(DatagenError, match=r"cut\.jpg.*truncated"):
        read_panorama(p)


def test_truncated_png(tmp_path):
    data = cv2.imencode(".png", gradient(256, 128))[1].tobytes()
    p = tmp_path / "cut.png"
    p.write_bytes(data[: len(data) - 20])
    with pytest.raises(DatagenError, match=r"cut\.png.*truncated"):
        read_panorama(p)


def test_trailing_bytes_after_jpeg_end_are_accepted(tmp_path):
    data = jpeg(gradient(128, 64)) + b"\x00" * 16 + b"trailer"
    assert read_panorama(data).shape == (64, 128, 3)


@pytest.mark.parametrize("w,h", [(100, 40), (64, 64), (128, 65)])
def test_not_two_to_one(tmp_path, w, h):
    p = tmp_path / "square.jpg"
    p.write_bytes(jpeg(gradient(w, h)))
    with pytest.raises(DatagenError, match=rf"square\.jpg.*not a 2:1.*{w}x{h}"):
        read_panorama(p)
    p = tmp_path / "square.png"
    p.write_bytes(cv2.imencode(".png", gradient(w, h))[1].tobytes())
    with pytest.raises(DatagenError, match=r"square\.png.*not a 2:1"):
        read_panorama(p)


def _patch_jpeg_size(data: bytes, w: int, h: int) -> bytes:
    i = data.index(b"\xff\xc0")  # baseline SOF: FF C0, length, precision, height, width
    return data[: i + 5] + struct.pack(">HH", h, w) + data[i + 9:]


def test_too_wide_is_rejected_from_the_header(tmp_path):
    # a real 16386 x 8193 image would take 400 MB; the header alone must be enough to refuse it
    w = MAX_WIDTH + 2
    p = tmp_path / "huge.jpg"
    p.write_bytes(_patch_jpeg_size(jpeg(gradient(64, 32)), w, w // 2))
    with pytest.raises(DatagenError, match=rf"huge\.jpg.*wider than {MAX_WIDTH}"):
        read_panorama(p)
    png = bytearray(cv2.imencode(".png", gradient(64, 32))[1].tobytes())
    png[16:24] = struct.pack(">II", w, w // 2)
    p = tmp_path / "huge.png"
    p.write_bytes(bytes(png))
    with pytest.raises(DatagenError, match=r"huge\.png.*wider than"):
        read_panorama(p)


def test_empty_file_and_missing_file(tmp_path):
    p = tmp_path / "empty.jpg"
    p.write_bytes(b"")
    with pytest.raises(DatagenError, match=r"empty\.jpg.*empty"):
        read_panorama(p)
    with pytest.raises(DatagenError, match=r"missing\.jpg.*cannot read"):
        read_panorama(tmp_path / "missing.jpg")


@pytest.mark.parametrize("min_width,expect", [(None, 1024), (1024, 1024), (600, 1024), (512, 512),
                                              (300, 512), (256, 256), (128, 128), (100, 128), (1, 128)])
def test_reduced_size_decode(min_width, expect):
    data = sample_file().read_bytes()
    full = read_panorama(data)
    assert full.shape[:2] == (512, 1024)
    img = read_panorama(data, min_width=min_width)
    assert img.shape == (expect // 2, expect, 3)
    # DCT scaling is a proper reduction: close to area-averaging the full decode
    ref = cv2.resize(full, (expect, expect // 2), interpolation=cv2.INTER_AREA)
    assert np.abs(img.astype(float) - ref).mean() < 3.0


def test_reduced_size_decode_of_png_is_area_averaged():
    noise = np.random.default_rng(0).integers(0, 256, (256, 512, 3), dtype=np.uint8)
    img = read_panorama(cv2.imencode(".png", noise)[1].tobytes(), min_width=128)
    assert img.shape == (64, 128, 3)
    # each pixel averages its whole 4x4 block (a decoder's bilinear shrink would use 4 of the 16)
    assert np.array_equal(img, cv2.resize(noise, (128, 64), interpolation=cv2.INTER_AREA))
    assert img.std() < 25  # uniform noise: std 74 / sqrt(16) ~ 18.5


@pytest.mark.parametrize("w", [1026, 1030])
def test_reduced_size_decode_keeps_two_to_one(w):
    data = jpeg(gradient(w, w // 2))
    img = read_panorama(data, min_width=200)
    assert img.shape[1] == 2 * img.shape[0] and abs(img.shape[1] - w / 4) <= 2


def test_needed_width():
    assert needed_width(256, 90.0) == 1024
    assert needed_width(256, 60.0) == 1536
    assert needed_width(100, 90.0) == 400
    assert needed_width(255, 90.0) == 1020
    assert needed_width(1, 179.0) == 4  # rounded up to an even width


def _with_exif_orientation(data: bytes, orientation: int) -> bytes:
    tiff = (b"MM\x00\x2a\x00\x00\x00\x08" + b"\x00\x01"
            + b"\x01\x12\x00\x03\x00\x00\x00\x01" + struct.pack(">H", orientation) + b"\x00\x00"
            + b"\x00\x00\x00\x00")
    payload = b"Exif\x00\x00" + tiff
    return data[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + data[2:]


def test_exif_orientation_is_ignored():
    data = _with_exif_orientation(jpeg(gradient(128, 64)), 6)  # "rotate 90 degrees"
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape[:2] == (128, 64)  # OpenCV turns it
    img = read_panorama(data)
    assert img.shape == (64, 128, 3)
    assert np.array_equal(img, read_panorama(jpeg(gradient(128, 64))))
