"""Panorama decoding: validation errors name the file and the reason; reduced-size decode."""
from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from datagen import DatagenError
from datagen.sources.panorama import (MAX_WIDTH, PanoramaHeader, check_resolution, needed_width, probe_panorama,
                                      read_panorama)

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


# --- damaged entropy-coded data: libjpeg warns on stderr and decodes on; we refuse ---

def _zeroed_middle(data: bytes, lo: float = 1 / 3, hi: float = 1 / 2) -> bytes:
    n = len(data)
    out = bytearray(data)
    out[int(n * lo):int(n * hi)] = bytes(int(n * hi) - int(n * lo))
    assert out[-2:] == b"\xff\xd9"  # the end marker is intact: no truncation check can see it
    return bytes(out)


@pytest.mark.parametrize("name,min_width", [("city", None), ("city", 256), ("interior", None)])
def test_zeroed_middle_of_a_real_jpeg_is_a_decode_error(tmp_path, capfd, name, min_width):
    good = sample_file(name).read_bytes()
    p = tmp_path / f"{name}-zeroed.jpg"
    p.write_bytes(_zeroed_middle(good))
    # what OpenCV alone does: an image of the right shape, garbage in its lower half
    raw = cv2.imdecode(np.frombuffer(p.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    assert raw is not None and raw.shape == (512, 1024, 3)
    capfd.readouterr()
    with pytest.raises(DatagenError, match=rf"{name}-zeroed\.jpg: damaged image data \(libjpeg: Corrupt JPEG data"):
        read_panorama(p, min_width=min_width)
    assert "Corrupt JPEG" not in capfd.readouterr().err  # reported once, in the error
    assert read_panorama(good, min_width=min_width).shape[1] == (min_width or 1024)  # the intact file still reads


def test_other_stderr_text_during_decode_is_passed_on(monkeypatch, capfd):
    import os
    import datagen.sources.panorama as pano

    real = cv2.imdecode

    def noisy(buf, flags):
        os.write(2, b"some other library: hello\n")
        return real(buf, flags)

    monkeypatch.setattr(pano.cv2, "imdecode", noisy)
    img = read_panorama(jpeg(gradient(128, 64)))
    assert img.shape == (64, 128, 3)
    assert "some other library: hello" in capfd.readouterr().err

    def corrupt(buf, flags):
        os.write(2, b"before\nCorrupt JPEG data: premature end of data segment\nafter\n")
        return real(buf, flags)

    monkeypatch.setattr(pano.cv2, "imdecode", corrupt)
    with pytest.raises(DatagenError, match=r"blob: damaged image data \(libjpeg: Corrupt JPEG data: premature end"):
        read_panorama(jpeg(gradient(128, 64)), name="blob")
    err = capfd.readouterr().err
    assert "before" in err and "after" in err and "Corrupt" not in err


def test_decodes_in_threads_get_their_own_warnings(capfd):
    import os
    from concurrent.futures import ThreadPoolExecutor
    good = sample_file("city").read_bytes()
    bad = _zeroed_middle(good)

    def one(k):
        try:
            read_panorama(bad if k % 3 == 0 else good, name=f"p{k}", min_width=256 if k % 2 else None)
            return k, "ok"
        except DatagenError as e:
            return k, str(e)

    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(one, range(24)))
    for k, r in results:
        assert (r == "ok") == (k % 3 != 0), (k, r)
        assert r == "ok" or r.startswith(f"p{k}: damaged image data")
    capfd.readouterr()
    os.write(2, b"stderr is back\n")  # the C-level stderr was restored, not left in a capture
    assert capfd.readouterr().err == "stderr is back\n"


# --- the header alone: probe_panorama ---

def test_probe_reads_the_ends_only(tmp_path, monkeypatch):
    import datagen.sources.panorama as pano
    p = tmp_path / "a.jpg"
    p.write_bytes(_zeroed_middle(sample_file().read_bytes()))  # decoding fails; header and end are fine
    monkeypatch.setattr(pano, "read_file", None)  # a whole-file read would now fail
    assert probe_panorama(p) == PanoramaHeader("jpeg", 1024, 512)
    png = cv2.imencode(".png", gradient(64, 32))[1].tobytes()
    (tmp_path / "b.png").write_bytes(png)
    assert probe_panorama(tmp_path / "b.png") == PanoramaHeader("png", 64, 32)


def test_probe_finds_a_frame_header_behind_big_segments(tmp_path):
    data = jpeg(gradient(128, 64))
    app = b"\xff\xe2" + struct.pack(">H", 65535) + bytes(65533)  # three 64 KB APP2 segments (an ICC profile)
    p = tmp_path / "icc.jpg"
    p.write_bytes(data[:2] + app * 3 + data[2:])
    assert probe_panorama(p) == PanoramaHeader("jpeg", 128, 64)
    assert read_panorama(p).shape == (64, 128, 3)


@pytest.mark.parametrize("content,needle", [
    (b"", "empty file"),
    (b"GIF89a" + bytes(100), "neither JPEG nor PNG"),
    (b"\xff\xd8\xff\xe0\x00\x10JFIF" + bytes(6), "no JPEG size header"),
])
def test_probe_refuses_with_the_file_name(tmp_path, content, needle):
    p = tmp_path / "x.img"
    p.write_bytes(content)
    with pytest.raises(DatagenError, match=rf"x\.img: .*{needle}"):
        probe_panorama(p)


@pytest.mark.parametrize("w,h,needle", [(2, 1, "too small to sample"), (300, 100, "not a 2:1"),
                                        (MAX_WIDTH + 2, MAX_WIDTH // 2 + 1, "wider than")])
def test_probe_checks_the_size(tmp_path, w, h, needle):
    p = tmp_path / "s.jpg"
    p.write_bytes(_patch_jpeg_size(jpeg(gradient(64, 32)), w, h))
    with pytest.raises(DatagenError, match=rf"s\.jpg: .*{needle}"):
        probe_panorama(p)
    if (w, h) == (2, 1):  # a real 2x1 image, decoded
        p.write_bytes(jpeg(gradient(2, 1)))
        with pytest.raises(DatagenError, match=r"s\.jpg: panorama 2x1 is too small to sample"):
            read_panorama(p)


def test_check_resolution_quarter_of_the_needed_width():
    need = 256 * 360 // 90  # pixel pitch of a 256-px, 90-degree crop: 1024 px per turn
    check_resolution("a.jpg", need // 4, need // 8, 256, 90.0)  # exactly a quarter: fine
    with pytest.raises(DatagenError, match=r"a\.jpg: panorama 254x127 is too small for 256x256 crops at fov 90 "
                                           r"\(needs >= 256 px wide, 1024 for full detail\)"):
        check_resolution("a.jpg", need // 4 - 2, need // 8 - 1, 256, 90.0)


def test_probe_sees_a_missing_end_marker(tmp_path):
    data = sample_file().read_bytes()
    p = tmp_path / "cut.jpg"
    p.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(DatagenError, match=r"cut\.jpg: truncated JPEG"):
        probe_panorama(p)
    p.write_bytes(data + bytes(8000))  # zeros after the end marker: complete (read_panorama agrees)
    assert probe_panorama(p).width == 1024 and read_panorama(p).shape[1] == 1024
    png = cv2.imencode(".png", gradient(64, 32))[1].tobytes()
    p = tmp_path / "z.png"
    p.write_bytes(png + bytes(8000))
    assert probe_panorama(p).width == 64 and read_panorama(p).shape[1] == 64
    p.write_bytes(png[:-30] + bytes(8000))
    with pytest.raises(DatagenError, match=r"z\.png: truncated PNG"):
        probe_panorama(p)
