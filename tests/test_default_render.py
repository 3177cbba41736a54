"""The default camera's render is byte-identical to the one before per-view cameras existed.

A small default render (the three panoramas embedded then, 8 views each, 256 px, 90 deg, pinhole, roll 0)
is compared with digests recorded from main at commit 22938f5 (the last renderer without cameras):
the sha256 of its view shards' JPEG members (key + bytes, shard order), and of their JSON members
with only the fields that render wrote (views.parquet's newer camera columns stripped, the rest
re-encoded exactly as it encodes: json.dumps with separators (",", ":")).

Recorded digests rather than a render of main on the fly: the test must keep its teeth after this
branch is merged into main (a comparison with "main" would then compare the code with itself) and
run in a copy of the tree without git history (bench/mutants.py). JPEG bytes depend on the libjpeg
inside OpenCV, so the digests name the OpenCV version they were made with; with another version
the test skips and says so. To record them again from that commit:

    mkdir /tmp/ref && git archive 22938f5 | tar -x -C /tmp/ref
    PYTHONPATH=/tmp/ref python tests/test_default_render.py      # prints: OpenCV version, JPEG, JSON digests
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import cv2
import pytest

REFERENCE_COMMIT = "22938f5"
OPENCV = "5.1.0"  # cv2.__version__ the digests were made with
JPEG_SHA256 = "05f53398826fe22b2055f922a1cc748ea0aa2598d9793bb5b08ed411a8e27eff"
JSON_SHA256 = "d3f1254dc8f92b1794ac2c443c3f05ba0b1cc82635afaf98ec24c8de6282ef5d"
PANORAMAS_THEN = ("city", "courtyard", "interior")
FIELDS_THEN = ["view_id", "pano_id", "scene_id", "yaw_deg", "pitch_deg", "roll_deg", "fov_deg", "width", "height",
               "heading_deg", "pano_pitch_deg", "pano_roll_deg", "world_yaw_deg", "east_m", "north_m", "up_m",
               "rotation"]


def default_render_digests(out: Path) -> tuple[str, str, int]:
    """(sha256 of the JPEG members, sha256 of the JSON members restricted to FIELDS_THEN, views)."""
    from datagen.shards.tar import read_shard
    from datagen.views.render import render_dataset

    # the three panoramas the package shipped then (it ships five now), as the embedded default cut them
    import shutil
    src = out.parent / "then"
    src.mkdir()
    for name in PANORAMAS_THEN:
        shutil.copy(Path(__file__).resolve().parents[1] / "datagen" / "data" / "panoramas" / f"{name}.jpg", src)
    render_dataset(src, out, views_per_pano=8, workers=1, progress=False)
    jpg, js, n = hashlib.sha256(), hashlib.sha256(), 0
    for shard in sorted((out / "views").glob("*.tar")):
        for key, parts in read_shard(shard):
            jpg.update(key.encode() + b"\0" + parts["jpg"])
            meta = json.loads(parts["json"])
            js.update(json.dumps({f: meta[f] for f in FIELDS_THEN}, separators=(",", ":")).encode() + b"\0")
            n += 1
    return jpg.hexdigest(), js.hexdigest(), n


def test_default_render_bytes_equal_the_reference_commit(tmp_path):
    if cv2.__version__ != OPENCV:
        pytest.skip(f"digests recorded with OpenCV {OPENCV}, this is {cv2.__version__}: JPEG bytes differ "
                    f"between libjpeg builds; record them again from {REFERENCE_COMMIT} (module docstring)")
    jpg, js, n = default_render_digests(tmp_path / "o")
    assert n == 24
    assert jpg == JPEG_SHA256  # the crops, byte for byte
    assert js == JSON_SHA256   # and every field the JSON held then, unchanged


def test_default_render_describes_its_pinhole_camera(tmp_path):
    """The default views' new columns hold the pinhole's values: f = 128 for 256 px at 90 deg, the
    centre at 127.5, no parameters, gravity the rotation's middle column."""
    import numpy as np

    from datagen.shards import manifest
    from datagen.views.render import render_dataset

    render_dataset(None, tmp_path / "o", views_per_pano=4, size=64, workers=1, progress=False)
    rows = manifest.read_table(tmp_path / "o" / "views.parquet", kind="views").to_pylist()
    for r in rows:
        assert (r["camera_model"], r["camera_params"], r["roll_deg"], r["width"], r["height"]) == ("pinhole", [], 0.0, 64, 64)
        assert r["fx"] == r["fy"] == pytest.approx(32.0, abs=1e-12) and r["cx"] == r["cy"] == 31.5
        assert r["fov_deg"] == r["vfov_deg"] == 90.0
        rot = np.reshape(r["rotation"], (3, 3))
        assert np.allclose(r["gravity"], rot[:, 1], atol=0)
        p = np.radians(r["pitch_deg"])
        assert np.allclose(r["gravity"], [0.0, np.cos(p), -np.sin(p)], atol=1e-15)  # roll 0: down in the image


if __name__ == "__main__":  # record the digests with whatever datagen is first on the path
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        print(cv2.__version__, *default_render_digests(Path(d) / "o"), file=sys.stdout)
