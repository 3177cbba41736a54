"""Mutation check: does `make test` catch the mistakes that would quietly make wrong data?

Each mutant is one deliberate mistake (a half-pixel shift, a flipped sign, a bin off by one, ...)
written as a replacement of a short code string. For every mutant the script copies the working
tree to a temporary folder, applies the replacement there, runs the test files that own that
code against the copy (PYTHONPATH = the copy) and reports:

    KILLED            a test failed (the mistake would not pass `make test`)
    SURVIVED          every test passed: a hole in the tests
    TARGET NOT FOUND  the code string is not in the package exactly once (the code moved or
                      changed): update the mutant; nothing was run
    EQUIVALENT        survived, but another check makes the mistake harmless (the reason is
                      stated with the mutant; it turns into SURVIVED if that check goes)

    .venv/bin/python bench/mutants.py [NAME ...] [--full] [--all] [--jobs N] [--tree DIR] [--list]

`--full` runs the whole suite for every mutant instead of the owning files (slow); `--all` runs
past the first failure and names every test that catches the mutant. The exit status is 0 only
when every mutant was killed. Not part of `make test` (minutes, not seconds).
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "datagen"

RENDER_TESTS = ("tests/test_perspective.py", "tests/test_nona.py")
LABEL_TESTS = ("tests/test_geometry.py", "tests/test_pair.py")
INDEX_TESTS = ("tests/test_loader_index.py",)
ORDER_TESTS = ("tests/test_pair_order.py",)
LOADER_TESTS = ("tests/test_loader.py",)
EXPORT_TESTS = ("tests/test_export.py",)
LENS_TESTS = ("tests/test_cameras.py", "tests/test_camera_views.py")
VIEW_LABEL_TESTS = ("tests/test_render.py", "tests/test_default_render.py")
LINK_TESTS = ("tests/test_links.py",)
WORK_TESTS = ("tests/test_pair_work.py",)
PAIR_CAMERA_TESTS = ("tests/test_pair_cameras.py",)
DISK_TESTS = ("tests/test_disk_full.py",)
OVERLAP_TESTS = ("tests/test_overlap.py",)
FIELD_TESTS = ("tests/test_fields.py",)
LETTERBOX_TESTS = ("tests/test_letterbox.py",)
WILD_TESTS = ("tests/test_export_wild.py",)
PAIR_OVERLAP_TESTS = ("tests/test_pair_overlap.py",)
ANGLE_MIX_TESTS = ("tests/test_pair_angle_mix.py",)


@dataclass(frozen=True)
class Mutant:
    name: str
    mistake: str
    edits: tuple[tuple[str, str], ...]  # (code, replacement): each code string once in the package
    tests: tuple[str, ...]
    equivalent: str = ""  # why surviving is harmless, for a mutant no test can kill
    # the same mistake in other versions of the code: the first variant whose code strings are
    # all found is applied
    variants: tuple[tuple[tuple[str, str], ...], ...] = ()


def m(name, mistake, edits, tests, equivalent="", variants=()) -> Mutant:
    return Mutant(name, mistake, tuple(edits), tuple(tests), equivalent, tuple(tuple(v) for v in variants))


MUTANTS = [
    # --- the renderer: sub-pixel offsets ---
    m("half-pixel-row", "panorama row centres off by half a pixel (renderer)",
      [("v0 = PAD - 0.5", "v0 = PAD - 0.0")], RENDER_TESTS,
      variants=[[("self._v0 = PAD - 0.5", "self._v0 = PAD - 0.0")]]),
    m("quarter-pixel-column", "panorama column centres off by a quarter pixel (renderer)",
      [("u0 = (lw // 2 if wide else 0) + PAD - 0.5", "u0 = (lw // 2 if wide else 0) + PAD - 0.25")], RENDER_TESTS,
      variants=[[("self._u0 = (lw // 2 if self._wide else 0) + PAD - 0.5",
                  "self._u0 = (lw // 2 if self._wide else 0) + PAD - 0.25")]]),
    m("half-pixel-crop", "crop pixel centres off by half a pixel (principal point at w/2 in index coordinates)",
      [("probe = cls(width, height, 1.0, 1.0, (width - 1) / 2.0, (height - 1) / 2.0, tuple(params))",
        "probe = cls(width, height, 1.0, 1.0, width / 2.0, (height - 1) / 2.0, tuple(params))")], RENDER_TESTS,
      variants=[[("xs = (np.asarray(cols, np.float64) - (self.width - 1) / 2.0)",
                  "xs = (np.asarray(cols, np.float64) - self.width / 2.0)")]]),
    m("half-pixel-geometry", "geometry.pixel_to_lonlat without the +0.5 pixel centre",
      [("lon = (np.asarray(u, float) + 0.5) / width * 360.0 - 180.0",
        "lon = (np.asarray(u, float) + 0.0) / width * 360.0 - 180.0")], ("tests/test_geometry.py", "tests/test_synth.py")),
    m("quarter-pixel-geometry", "geometry.lonlat_to_pixel off by a quarter pixel",
      [("u = (np.asarray(lon_deg, float) + 180.0) / 360.0 * width - 0.5",
        "u = (np.asarray(lon_deg, float) + 180.0) / 360.0 * width - 0.25")], ("tests/test_geometry.py", "tests/test_stats.py")),
    m("focal-off-by-one", "the renderer's focal length from (side - 1) / 2 instead of side / 2",
      [("f = (side / 2.0) / probe.radius(half)", "f = ((side - 1) / 2.0) / probe.radius(half)")], RENDER_TESTS,
      variants=[[("return (width / 2.0) / np.tan(np.deg2rad(fov_deg) / 2.0)",
                  "return ((width - 1) / 2.0) / np.tan(np.deg2rad(fov_deg) / 2.0)")]]),
    m("focal-off-by-one-geometry", "geometry.focal_px (synth world, intrinsics) from (width - 1) / 2",
      [("return (width / 2.0) / np.tan(np.deg2rad(fov_deg) / 2.0)",
        "return ((width - 1) / 2.0) / np.tan(np.deg2rad(fov_deg) / 2.0)")],
      ("tests/test_geometry.py", "tests/test_synth.py", "tests/test_pair_sift.py")),
    m("pole-clamped", "padding above the zenith repeats row 0 instead of crossing to the opposite meridian",
      [("dst[:width - half] = row[half:]", "dst[:width - half] = row[:width - half]"),
       ("dst[width - half:] = row[width - w:width - w + half]", "dst[width - half:] = row[width - half:]")],
      RENDER_TESTS),
    # --- the renderer: signs (the scalar per-view rotation) ---
    m("yaw-sign-render", "renderer turns left for + yaw",
      [("cy, sy = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))",
        "cy, sy = math.cos(math.radians(yaw)), -math.sin(math.radians(yaw))")], RENDER_TESTS),
    m("pitch-sign-render", "renderer looks down for + pitch",
      [("cp, sp = math.cos(math.radians(pitch)), math.sin(math.radians(pitch))",
        "cp, sp = math.cos(math.radians(pitch)), -math.sin(math.radians(pitch))")], RENDER_TESTS),
    m("roll-sign-render", "renderer turns the content anticlockwise for + roll",
      [("c, s = math.cos(math.radians(roll)), -math.sin(math.radians(roll))",
        "c, s = math.cos(math.radians(roll)), math.sin(math.radians(roll))")], RENDER_TESTS),
    m("heading-sign-render", "renderer adds the heading with the wrong sign (tilted panoramas)",
      [("r = _scalar_c2w(float(heading_deg) + float(yaw_deg), float(pitch_deg), float(roll_deg))",
        "r = _scalar_c2w(-float(heading_deg) + float(yaw_deg), float(pitch_deg), float(roll_deg))")], RENDER_TESTS),
    # --- cameras (issue 18): lens models, per-view draws, their labels ---
    m("roll-sign-views", "render cuts each view with the opposite of the roll its labels record",
      [("img = render(yaw_l[k], pitch_l[k], roll_l[k], camera=cams[k]", "img = render(yaw_l[k], pitch_l[k], -roll_l[k], camera=cams[k]")],
      VIEW_LABEL_TESTS),
    m("roll-sign-labels", "the stored rotation rolls the other way from the crop",
      [("rot = world_to_camera(world_yaw, views.pitch, views.roll)", "rot = world_to_camera(world_yaw, views.pitch, -views.roll)")],
      VIEW_LABEL_TESTS),
    m("fx-fy-swapped", "a camera's normalised coordinates divide u by fy and v by fx",
      [("return (np.asarray(u, np.float64) - self.cx) / self.fx, (np.asarray(v, np.float64) - self.cy) / self.fy",
        "return (np.asarray(u, np.float64) - self.cx) / self.fy, (np.asarray(v, np.float64) - self.cy) / self.fx")],
      LENS_TESTS),
    m("fx-fy-swapped-planar", "the renderer's pinhole rays scale y by fy / fx instead of fx / fy",
      [("ys = ys * (camera.fx / camera.fy)", "ys = ys * (camera.fy / camera.fx)")], ("tests/test_camera_views.py",)),
    m("fx-fy-swapped-labels", "views.parquet stores fy as fx and fx as fy",
      [('"fx": [c.fx for c in cams], "fy": [c.fy for c in cams]', '"fx": [c.fy for c in cams], "fy": [c.fx for c in cams]')],
      VIEW_LABEL_TESTS,
      equivalent="render draws square pixels only (fx == fy in every row it writes); the camera interface's own "
                 "swap is fx-fy-swapped, killed by the lens tests"),
    m("k1-sign", "the radial lens distorts with -k1",
      [("return t * (1.0 + t2 * (k1 + k2 * t2))", "return t * (1.0 + t2 * (-k1 + k2 * t2))")], LENS_TESTS),
    m("k1-sign-labels", "views.parquet stores the lens parameters negated",
      [('"camera_params": [list(c.params) for c in cams]', '"camera_params": [[-x for x in c.params] for c in cams]')],
      VIEW_LABEL_TESTS),
    m("portrait-transposed", "portrait views drawn landscape and landscape ones portrait",
      [("w, h = (short, spec.size) if portrait[k] else (spec.size, short)",
        "w, h = (spec.size, short) if portrait[k] else (short, spec.size)")], ("tests/test_distributions.py",)),
    # --- cameras (issue 18): overlap as a fraction, Perspective Fields ---
    m("overlap-direction-swapped", "pair_overlaps returns (image 2 in image 1, image 1 in image 2)",
      [("return _exact_chunks(cams1, cams2, r, both=True)", "return _exact_chunks(cams1, cams2, r, both=True)[::-1]")],
      OVERLAP_TESTS),
    m("overlap-rotation-transposed", "the exact overlap carries camera 2's planes into camera 1 with R, not R^T",
      [("lines.append(tuple(n0 * r[:, 0, k] + n1 * r[:, 1, k] + n2 * r[:, 2, k] for k in range(3)))",
        "lines.append(tuple(n0 * r[:, k, 0] + n1 * r[:, k, 1] + n2 * r[:, k, 2] for k in range(3)))")], OVERLAP_TESTS),
    m("overlap-half-pixel", "camera 2's left edge at u = 0 instead of -1/2 (exact and pinhole grid)",
      [("return [(c.fx, z, c.cx + 0.5), (-c.fx, z, c.width - 0.5 - c.cx),",
        "return [(c.fx, z, c.cx + 0.0), (-c.fx, z, c.width - 0.5 - c.cx),")], OVERLAP_TESTS),
    m("overlap-grid-unrefined", "the grid takes the boundary's crossings from the linear estimate for every lens",
      [("REFINE_STEPS = 6", "REFINE_STEPS = 0")], OVERLAP_TESTS),
    m("overlap-lens-params-misaligned", "the grid's per-camera lens parameters shifted by one camera (np.roll)",
      [("tuple(self.params[:, j][ex] for j in range(self.params.shape[1]))",
        "tuple(np.roll(self.params[:, j], 1)[ex] for j in range(self.params.shape[1]))")],
      OVERLAP_TESTS + PAIR_OVERLAP_TESTS),
    m("up-field-sign", "the up vector (and latitude) from gravity rather than its negative",
      [("return -g / n", "return g / n")], FIELD_TESTS),
    m("up-field-azimuthal-sign", "the up field's azimuthal component turned the other way",
      [("e_phi = -e[..., 0] * sp + e[..., 1] * cp", "e_phi = e[..., 0] * sp + e[..., 1] * cp")], FIELD_TESTS),
    m("up-field-fx-fy-swapped", "the up field scales the image directions by fy, fx instead of fx, fy",
      [("du, dv = camera.fx * dx, camera.fy * dy", "du, dv = camera.fy * dx, camera.fx * dy")], FIELD_TESTS),
    m("ucm-jacobian", "the unified lens's radial Jacobian drops xi cos theta",
      [("return (1.0 + xi * c) / ((xi + c) ** 2)", "return (1.0 + xi) / ((xi + c) ** 2)")], FIELD_TESTS),
    m("letterbox-mask-off-by-one", "the letterbox's valid-pixel mask one row below the image",
      [("mask[oy:oy + nh, ox:ox + nw] = True", "mask[oy + 1:oy + nh + 1, ox:ox + nw] = True")], LETTERBOX_TESTS),
    m("letterbox-K-unscaled", "the letterboxed camera keeps the focal length and principal point of before the resize",
      [("    c = camera.resized(nw, nh)\n", "    c = camera\n")], LETTERBOX_TESTS),
    m("letterbox-no-offset", "the letterboxed camera's principal point not moved by the horizontal offset",
      [("cx=c.cx + ox, cy=c.cy + oy", "cx=c.cx, cy=c.cy + oy")], LETTERBOX_TESTS),
    m("loader-K-stretch-for-letterbox", "the loader's letterboxed batches carry the stretched camera's K",
      [("cam = letterbox.letterbox_camera(cam, size) if cam is not None else None",
        "cam = letterbox.stretch_camera(cam, size) if cam is not None else None")], ("tests/test_loader_views.py",)),
    m("loader-fields-unmasked", "the loader's fields keep values on the letterbox's padding",
      [("up[~mask], lat[~mask] = np.nan, np.nan", "pass")], ("tests/test_loader_views.py",)),
    m("portrait-transposed-labels", "views.parquet swaps each view's width and height",
      [('"width": [c.width for c in cams], "height": [c.height for c in cams]',
        '"width": [c.height for c in cams], "height": [c.width for c in cams]')], VIEW_LABEL_TESTS),
    m("fov-axis-vertical", "a vertical fov is laid across the width",
      [('side = {"horizontal": width, "vertical": height, "long": max(width, height)}[axis]',
        'side = {"horizontal": width, "vertical": width, "long": max(width, height)}[axis]')], LENS_TESTS),
    m("gravity-row", "gravity read from a row of the world-to-camera rotation instead of its column",
      [("return np.asarray(r_w2c, np.float64)[..., :, 1]", "return np.asarray(r_w2c, np.float64)[..., 1, :]")],
      VIEW_LABEL_TESTS),
    m("fill-ignored", "pixels outside a lens's valid field keep whatever the optical axis shows",
      [("        if valid is not None:\n            out[~valid] = FILL", "        if False:\n            out[~valid] = FILL")],
      ("tests/test_camera_views.py",)),
    m("coarse-check-loose", "a coarse map is taken on its measured error with ten times the tolerance",
      [("COARSE_CHECK_TOL = 0.08", "COARSE_CHECK_TOL = 0.8")], ("tests/test_camera_views.py",)),
    # --- labels: signs, frames, bins ---
    m("yaw-sign-label", "camera_to_world turns left for + yaw (the stored rotations)",
      [("return rot_y(yaw) @ rot_x(pitch) @ rot_z(-roll)", "return rot_y(-yaw) @ rot_x(pitch) @ rot_z(-roll)")],
      LABEL_TESTS),
    m("pitch-sign-label", "camera_to_world looks down for + pitch",
      [("return rot_y(yaw) @ rot_x(pitch) @ rot_z(-roll)", "return rot_y(yaw) @ rot_x(-pitch) @ rot_z(-roll)")],
      LABEL_TESTS),
    m("roll-sign-label", "camera_to_world rolls the wrong way",
      [("return rot_y(yaw) @ rot_x(pitch) @ rot_z(-roll)", "return rot_y(yaw) @ rot_x(pitch) @ rot_z(roll)")],
      LABEL_TESTS),
    m("heading-sign-geometry", "geometry.camera_to_panorama subtracts the heading",
      [("r_c2w = camera_to_world(np.asarray(heading_deg, float) + yaw_deg, pitch_deg, roll_deg)",
        "r_c2w = camera_to_world(-np.asarray(heading_deg, float) + yaw_deg, pitch_deg, roll_deg)")],
      ("tests/test_geometry.py", "tests/test_perspective.py")),
    m("heading-sign-views", "render stores world yaw = yaw - heading",
      [("world_yaw = wrap_deg(p.heading_deg + views.yaw)", "world_yaw = wrap_deg(views.yaw - p.heading_deg)")],
      ("tests/test_render.py", "tests/test_pair.py")),
    m("translation-sign", "pair translation from camera 2 to camera 1",
      [("d = np.take(enu, i2, axis=0) - np.take(enu, i1, axis=0)",
        "d = np.take(enu, i1, axis=0) - np.take(enu, i2, axis=0)")], ("tests/test_pair.py",),
      variants=[[("d = enu[i2] - enu[i1]", "d = enu[i1] - enu[i2]")]]),
    m("translation-up-sign", "ENU up mapped to world up instead of down (y down)",
      [("return np.stack([enu[..., 0], -enu[..., 2], enu[..., 1]], axis=-1)",
        "return np.stack([enu[..., 0], enu[..., 2], enu[..., 1]], axis=-1)")], LABEL_TESTS),
    m("bin-off-by-one", "angle_to_bin one bin up",
      [("k = np.floor(wrap_deg(a) + 180.0).astype(np.int64)", "k = np.floor(wrap_deg(a) + 181.0).astype(np.int64)")],
      LABEL_TESTS),
    m("bin-centre", "bin_to_angle gives the bin's lower edge, not its centre",
      [("return -180.0 + np.asarray(k, float) + 0.5", "return -180.0 + np.asarray(k, float)")],
      ("tests/test_geometry.py", "tests/test_evaluate.py")),
    m("relative-rotation-transposed", "relative rotation R1 R2^T (camera 2 to camera 1)",
      [("return r2_w2c @ np.swapaxes(r1_w2c, -1, -2)", "return r1_w2c @ np.swapaxes(r2_w2c, -1, -2)")],
      LABEL_TESTS),
    # --- the pair units' shortcuts: each must keep the bytes ---
    m("pair-gather-layout", "labels gather view rotations C-ordered (matmul then hands BLAS other operands)",
      [("    if m.flags.c_contiguous:\n        return np.take(m, rows, axis=0)", "    if True:\n        return np.take(m, rows, axis=0)")],
      ("tests/test_pair_units.py",)),
    m("pair-draw-merge", "draw rounds merged by an unstable sort",
      [('        o = np.argsort(g, kind="stable")', "        o = np.argsort(g)")], ("tests/test_pair_units.py",)),
    m("pair-held-test-rows", "a shuffle drops the test rows it held",
      [("        yield from held\n", "        held.clear()\n")], ("tests/test_pair_units.py",)),
    m("pair-key-order", "candidates sorted unstably even where keys are equal",
      [('return np.argsort(key, kind="stable") if len(ks) and bool((ks[1:] == ks[:-1]).any()) else order',
        "return order")], ("tests/test_pair_units.py",)),
    # --- the order of pairs: independent of every label (issue: pairs sorted by class) ---
    m("mix-front-of-order", "each overlap class keeps its quota from the front of the order (the old mix)",
      [('flat_keep[:, cell] = rng.multivariate_hypergeometric(flat_counts[:, cell], q, method="marginals")',
        'flat_keep[:, cell] = np.clip(q - (np.cumsum(flat_counts[:, cell]) - flat_counts[:, cell]), 0, '
        'flat_counts[:, cell])')], ORDER_TESTS),
    m("select-by-order-key", "a cut keeps the candidates with the smallest order keys",
      [('return combine(purpose(seed, "select"), np.asarray(key, np.uint64))', "return np.asarray(key, np.uint64)")],
      ORDER_TESTS),
    m("sorted-by-class", "each bucket writes its pairs sorted by overlap class",
      [("return kept[key_order(key[kept])]", "return kept[np.lexsort((key[kept], np.asarray(cls)[kept]))]")],
      ORDER_TESTS),
    m("test-ignores-mix", "--test-pairs cuts the test split to its natural shares",
      [("quota[1] = apportion(int(test_pairs), quota[1])", "quota[1] = apportion(int(test_pairs), totals[1])")],
      ORDER_TESTS),
    m("verify-ignores-order", "verify does not test the order",
      [("if o.p < ORDER_ALPHA and w is not None:", "if False:")], ORDER_TESTS),
    # --- images against their labels ---
    m("loader-swaps-images", "the loader's decode_pair reads img1 from img2.jpg and img2 from img1.jpg",
      [('"img1": decode_image(parts["img1.jpg"]', '"img1": decode_image(parts["img2.jpg"]'),
       ('"img2": decode_image(parts["img2.jpg"]', '"img2": decode_image(parts["img1.jpg"]')], ("tests/test_loader.py",)),
    m("collate-swaps-images", "the loader's collate puts img2 in the img1 planes",
      [('for i, k in enumerate(("img1", "img2")):', 'for i, k in enumerate(("img2", "img1")):')],
      ("tests/test_loader.py",)),
    m("pair-shard-swaps-images", "pair shards store view 2's JPEG as img1",
      [('{"img1.jpg": img[0], "img2.jpg": img[1], "json": js}', '{"img1.jpg": img[1], "img2.jpg": img[0], "json": js}')],
      ("tests/test_pair.py",)),
    # --- resume keeps stale data ---
    m("resume-ignores-fingerprint", "render resume keeps a unit whatever its inputs were",
      [('info.get("fingerprint") != unit.fingerprint', "False")], ("tests/test_render.py", "tests/test_resume.py")),
    m("resume-ignores-panorama-file", "render resume does not notice a changed panorama file",
      [("file_size=_file_size(p.path)", "file_size=None")], ("tests/test_render.py", "tests/test_resume.py"),
      variants=[[('if now != info["pano_sha256"].get(p.pano_id):', "if False:")]]),  # content hashes
    m("resume-ignores-params", "render resume fingerprint ignores the data parameters",
      [('doc = {"params": params, "format_version": FORMAT_VERSION,', 'doc = {"params": {}, "format_version": FORMAT_VERSION,')],
      ("tests/test_render.py", "tests/test_resume.py"),
      equivalent="render refuses an output folder stamped with other data parameters before any unit is "
                 "resumed (dataset.json, or each part's datagen_dataset stamp), so a unit's params never differ"),
    m("resume-trusts-shard", "render resume keeps a unit whose shard changed on disk",
      [('if _file_size(str(shard)) != info["size"] or sha256_file(shard) != info["sha256"]:', "if False:")],
      ("tests/test_render.py", "tests/test_resume.py")),
    # --- the index store: samples read by reference ---
    m("index-offset-off-by-one", "the index store's view reads start one byte late",
      [("todo.append((self.url(rel), off, size))", "todo.append((self.url(rel), off + 1, size))")], INDEX_TESTS),
    m("index-swaps-images", "the index store's sample holds view 2's JPEG as img1",
      [('parts = {"img1.jpg": views[0][0], "img2.jpg": views[1][0], "json": jsons[i] if not bad else b""}',
        'parts = {"img1.jpg": views[1][0], "img2.jpg": views[0][0], "json": jsons[i] if not bad else b""}')],
      INDEX_TESTS),
    m("index-test-row0", "the index store's test shards start at row 0 (the train rows not skipped)",
      [("Planned(split, f\"{PAIRS_DIR}/{shard_name(split, k)}\", row + k * shard_size,",
        "Planned(split, f\"{PAIRS_DIR}/{shard_name(split, k)}\", k * shard_size,")], INDEX_TESTS),
    m("index-row0-unchecked", "a worker reads one row late and does not check its rows",
      [("cols = rows.take(row0 + a, b - a)", "cols = rows.take(row0 + a + 1, b - a)"),
       ("_check_rows(src, cols, rel, a, row0 + a)", "pass")], INDEX_TESTS),
    m("index-plan-rows-unchecked", "building the loader does not check the first and last row groups against the plan",
      [("check_plan_rows(path, parts[i][1].read_row_group(", "(lambda *a: None)(path, parts[i][1].read_row_group(")], INDEX_TESTS),
    m("index-rows-unchecked", "a worker does not check that the rows it reads are the plan's",
      [("_check_rows(src, cols, rel, a, row0 + a)", "pass")], INDEX_TESTS),
    m("index-no-jpeg-check", "view bytes are not checked to be a whole JPEG",
      [('    if len(data) < 4 or data[:3] != b"\\xff\\xd8\\xff":', '    if False:'),
       ('    if data[-2:] != b"\\xff\\xd9":', '    if False:')], INDEX_TESTS),
    m("index-no-range-check", "a view range past its shard's recorded size is read anyway",
      [("if off < 0 or size < 1 or off + size > total:", "if off < 0 or size < 1:")], INDEX_TESTS),
    m("index-no-size-check", "a resized view shard is not refused when the loader is built",
      [("if got != sizes[rel]:", "if False:")], INDEX_TESTS),
    m("index-lost-not-counted", "a sample lost to an unreadable view shard is repeated but not counted",
      [('                        counters.add("skipped_samples")\n                        if last is None:',
        '                        if last is None:')], INDEX_TESTS),
    # --- issue 16: every reader checks what it reads (crc32), whole samples, names, one dataset version ---
    m("crc-compare-off", "crc_problem never reports a mismatch (every reader's checksum compare turned off)",
      [("    got = zlib.crc32(data)\n    if got != want:", "    got = zlib.crc32(data)\n    if False:")],
      (*LOADER_TESTS, *INDEX_TESTS, *EXPORT_TESTS)),
    m("loader-crc-off", "the shard store's loader does not check a sample's images against its JSON's crc32",
      [("problem = crc_problem(parts[member], labels[name])", "problem = None")], LOADER_TESTS),
    m("index-crc-off", "ViewReader (index store, export, preview, baseline) checks markers but not the crc32",
      [("problem = jpeg_problem(data) or crc_problem(data, refs[i][3])", "problem = jpeg_problem(data)")],
      (*INDEX_TESTS, *EXPORT_TESTS)),
    m("pair-copy-crc-off", "the pair-shard writer copies a view whose bytes are not its crc32",
      [("problem = crc_problem(data, ref[j][3][k])", "problem = None")], ("tests/test_pair.py",)),
    m("export-pair-crc-unchecked", "export takes a pair row whose view crc32 is not views.parquet's",
      [('if pairs[f"pano{n}"][k] != views["pano_id"][i] or pairs[f"view{n}_crc32"][k] != int(views["crc32"][i]):',
        'if pairs[f"pano{n}"][k] != views["pano_id"][i]:')], EXPORT_TESTS),
    m("export-id-unchecked", "export makes a file of a view id without the name check",
      [('storage.check_name(f"{vid}.jpg", "view id", where)', "pass")], EXPORT_TESTS),
    m("name-check-no-separator", "the one name checker lets path separators through",
      [("if _SEPARATOR.search(name):", "if False:")], (*EXPORT_TESTS, "tests/test_tar.py")),
    m("index-relpath-unchecked", "a view shard path from a pairs.parquet row is read without the path check",
      [("    why = storage.relpath_problem(rel)\n    if why:\n        return f\"view shard",
        "    why = None\n    if why:\n        return f\"view shard")], INDEX_TESTS),
    m("export-dest-unchecked", "export writes into a --dest holding another export or foreign files",
      [("_check_dest(dest, record, overwrite=overwrite)", "pass")], EXPORT_TESTS),
    m("export-resume-trusts-files", "a resumed export keeps an image already there without checking its content",
      [("and zlib.crc32(target.read_bytes()) == crc:", ":")], EXPORT_TESTS),
    m("preview-panorama-unchecked", "preview draws on a panorama whose sha256 changed since render",
      [("if sha is not None and content_sha256(data) != sha:", "if False:")], ("tests/test_stats.py",)),
    m("stats-counts-not-shares", "the stats histograms draw each split's counts, not its shares (a large train split dwarfs test)",
      [("hists = {s: c / c.sum() for s, c in counts.items()}", "hists = {s: c / 1.0 for s, c in counts.items()}")],
      ("tests/test_stats.py",)),
    m("eval-head-error-unwrapped", "evaluation's per-angle errors are not wrapped to [-180, 180)",
      [("return np.abs(geo.wrap_deg(np.asarray(pred_deg, float) - np.asarray(true_deg, float)))",
        "return np.abs(np.asarray(pred_deg, float) - np.asarray(true_deg, float))")],
      ("tests/test_evaluate.py",)),
    m("tar-interleaved-unchecked", "the tar reader merges a key's members interleaved with another key's",
      [("if k in seen:", "if False:")], ("tests/test_tar.py", *LOADER_TESTS)),
    m("tar-repeated-unchecked", "the tar reader lets a repeated member overwrite the first (another sample's image)",
      [("if ext in parts:", "if False:")], ("tests/test_tar.py", *LOADER_TESTS)),
    m("tar-long-names-truncated", "the tar writer puts a long name in the 100-byte ustar field without a pax header",
      [("if len(name) <= 100 and n.isascii():", "if n.isascii():"),
       ("h[0:len(name)] = name", "h[0:min(len(name), 100)] = name[:100]")], ("tests/test_tar.py",)),
    m("run-token-unchecked", "the loader takes samples of another pair run (the folder re-paired under it)",
      [("elif got != want:", "elif False:")], ("tests/test_concurrent_repair.py", *INDEX_TESTS)),
    m("repair-marks-after-removing", "a re-pair removes the old pair shards before dataset.json records the new run",
      [('    manifest.update_dataset(data_dir, "pair", {"status": "writing", "params": params, "run": token, "shards": []})\n'
        '    for rel in existing:', "    for rel in existing:"),
       ("        remove_temporaries(folder)\n    for r in _map(write_shard_unit",
        '        remove_temporaries(folder)\n    manifest.update_dataset(data_dir, "pair", {"status": "writing", '
        '"params": params, "run": token, "shards": []})\n    for r in _map(write_shard_unit')],
      ("tests/test_concurrent_repair.py",)),
    m("loader-writing-status-unchecked", "the shard-store loader reads a folder whose pair stage is still writing",
      [('doc = manifest.check_finished(folder, "pair", what="the loader")', "doc = manifest.read_dataset(folder)")],
      LOADER_TESTS),
    m("json-recursion-uncaught", "a deeply nested sample JSON raises RecursionError out of the loader",
      [("except RecursionError:  # nested deeper", "except ZeroDivisionError:  # nested deeper")], LOADER_TESTS),
    m("index-bad-row-raises", "a hand-edited index row (NaN label) raises from the JSON writer",
      [("jsons = sample_jsons(cols, [n for n in names if n in cols], strict=False)", "jsons = sample_jsons(cols, [n for n in names if n in cols])")], INDEX_TESTS),
    m("resume-types-unchecked", "train --resume takes a checkpoint's step/epoch/options of the wrong type",
      [("check_resume_state(ckpt_path, state, DEFAULTS)", "pass")],
      ("tests/test_train.py::test_resume_from_a_checkpoint_with_wrong_types_is_one_line",)),
    m("preset-step-epoch", "the training presets' step_epoch is 11, not the reference config's 10",
      [("step_epoch=10,           # trainer.opt.step_epoch", "step_epoch=11,           # trainer.opt.step_epoch")],
      ("tests/test_train.py::test_each_preset_is_its_reference_configuration",)),
    # --- writers (issue 16): links, work files, signals, full disks, object storage ---
    m("link-check-removed", "a folder a command writes into may be a symbolic link (refuse_link checks nothing)",
      [("if not is_url(path) and local_path(path).is_symlink():", "if False:")], LINK_TESTS),
    m("work-folder-shared", "every dataset's pair work goes into one folder of pairs.work (not one of its own)",
      [('"pair-" + hashlib.sha256(key.encode("utf-8")).hexdigest()[:16]', '"pair-shared"')], LINK_TESTS),
    m("lock-follows-link", "the lock file is opened through a symbolic link",
      [("os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW", "os.O_RDWR | os.O_CREAT")], LINK_TESTS),
    m("remove-tree-follows-links", "removing a work folder deletes the files of the folders its links point at",
      [("shutil.rmtree(local_path(folder))",
        "[os.unlink(os.path.join(r, n)) for r, _, ns in os.walk(local_path(folder), followlinks=True) for n in ns]; "
        "shutil.rmtree(local_path(folder), ignore_errors=True)")], LINK_TESTS),
    m("work-stamp-ignored", "a resumed pair takes any work file that exists",
      [('return stamp == {"kind": os.path.basename(os.path.dirname(os.fspath(path))), "plan": plan}', "return True")],
      WORK_TESTS),
    m("work-stamp-kind-ignored", "a resumed pair takes a work file of its plan whatever its kind",
      [('return stamp == {"kind": os.path.basename(os.path.dirname(os.fspath(path))), "plan": plan}',
        'return stamp["plan"] == plan')], WORK_TESTS),
    m("work-stamp-plan-ignored", "a resumed pair takes a work file of another plan (another seed)",
      [('return stamp == {"kind": os.path.basename(os.path.dirname(os.fspath(path))), "plan": plan}',
        'return stamp["kind"] == os.path.basename(os.path.dirname(os.fspath(path)))')], WORK_TESTS),
    m("sigterm-not-handled", "the command line leaves SIGTERM and SIGHUP to their default (the process dies, its workers go on)",
      [("old[s] = signal.signal(s, _stopped)", "pass")],
      ("tests/test_interrupt.py",)),
    m("sighup-ignore-overridden", "the command line handles SIGHUP even where it was ignored (nohup)",
      [("if signal.getsignal(s) == signal.SIG_DFL:", "if True:")], ("tests/test_interrupt.py",)),
    m("workers-keep-stop-signals", "workers ignore only SIGINT (a SIGTERM to the group kills them mid-unit)",
      [("    for s in STOP_SIGNALS:\n        signal.signal(s, signal.SIG_IGN)",
        "    for s in STOP_SIGNALS[:1]:\n        signal.signal(s, signal.SIG_IGN)")],
      ("tests/test_executor.py", "tests/test_interrupt.py")),
    m("driver-never-wakes", "the driver waits on a unit without waking (a signal another thread takes waits for the unit)",
      [("wait([f], timeout=WAKE_S)", "wait([f])")], ("tests/test_interrupt.py",)),
    m("stop-sends-sigterm", "stopping the workers sends SIGTERM, which they ignore",
      [("p.kill()  # SIGKILL", "p.terminate()  # SIGKILL")], ("tests/test_interrupt.py",)),
    m("scratch-temporaries-kept", "a stopped pair leaves its killed workers' temporaries in a linked pairs.work",
      [("locks.also_clean(folder)", "None")], ("tests/test_interrupt.py",)),
    m("lock-write-unchecked", "a failed write of the lock file is not turned into a line naming it",
      [("except OSError as e:  # a full disk, a quota", "except ImportError as e:  # a full disk, a quota")],
      DISK_TESTS),
    m("full-disk-net-removed", "a full disk raised outside storage is a traceback",
      [("FULL_DISK = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}", "FULL_DISK = set()")], DISK_TESTS),
    m("s3-buffered", "writes to S3 are buffered whole in memory and sent in one PUT",
      [('STREAMED = {"s3", "s3a"}', "STREAMED = set()")], ("tests/test_storage.py",)),
    m("s3-commit-on-failure", "a failed S3 write completes its upload (what was written appears under the final name)",
      [("raw.discard()  # AbortMultipartUpload", "raw.close()  # AbortMultipartUpload")], ("tests/test_storage.py",)),
    # --- issue 18, item 7: the in-the-wild and calibration exports ---
    m("wild-fov-degrees", "the in-the-wild export writes fov in degrees (its loader takes radians)",
      [('"fov": float(np.deg2rad(views["vfov_deg"][i]))}', '"fov": float(views["vfov_deg"][i])}')], WILD_TESTS),
    m("wild-xy-swapped", "the in-the-wild export writes pitch as x and yaw as y",
      [('"x": float(np.deg2rad(pairs[f"world_yaw{n}_deg"][k])),\n                              "y": float(np.deg2rad(pairs[f"pitch{n}_deg"][k])),\n                              "fov"',
        '"x": float(np.deg2rad(pairs[f"pitch{n}_deg"][k])),\n                              "y": float(np.deg2rad(pairs[f"world_yaw{n}_deg"][k])),\n                              "fov"')],
      WILD_TESTS),
    m("wild-overlap-directions-swapped", "the in-the-wild export's overlap fractions name the wrong direction",
      [('rec["overlap_fraction_12"], rec["overlap_fraction_21"] = float(f12[j]), float(f21[j])',
        'rec["overlap_fraction_12"], rec["overlap_fraction_21"] = float(f21[j]), float(f12[j])')], WILD_TESTS),
    m("wild-roll-unchecked", "the in-the-wild export writes views with roll (its x, y cannot say it)",
      [('(views["roll_deg"][rows].astype(float) != 0, "has roll', '(np.zeros(len(rows), bool), "has roll')],
      WILD_TESTS),
    m("wild-resume-trusts-files", "a resumed in-the-wild export keeps an image already there unchecked",
      [("and zlib.crc32(target.read_bytes()) == crc:", ":")], WILD_TESTS),
    m("wild-link-unchecked", "the in-the-wild and calibration exports write into a pano folder that is a link",
      [("    storage.refuse_link(*sorted({dest / views[\"pano_id\"][i] for i in used.values()}))\n    makedirs(dest)\n    with atomic_write(dest / RECORD) as f:\n        f.write(manifest.json_bytes(record, indent=2) + b\"\\n\")\n\n\n",
        "    makedirs(dest)\n    with atomic_write(dest / RECORD) as f:\n        f.write(manifest.json_bytes(record, indent=2) + b\"\\n\")\n\n\n")], WILD_TESTS),
    m("calibration-hfov-is-vfov", "the calibration table's hfov_deg is the vertical fov",
      [('fl(views["fov_deg"][i]), views["camera_model"][i]', 'fl(views["vfov_deg"][i]), views["camera_model"][i]')],
      WILD_TESTS),
    # --- each view's camera in the pair rows (issue 18, item 3) ---
    m("pair-camera-fx1-from-view2", "a pair row's fx1 is its second view's",
      [('rows = r1 if "1" in name else r2', 'rows = r1 if "1" in name and name != "fx1" else r2')],
      PAIR_CAMERA_TESTS),
    m("pair-camera-gravity-sign", "a pair row's gravity is its views' negated (world up, not down)",
      [("cameras[name] = pa.nulls(len(rows), field.type) if src is None else src.take(rows).cast(field.type)",
        "cameras[name] = pa.nulls(len(rows), field.type) if src is None else (list_column(-np.array("
        "src.take(rows).to_pylist(), np.float64).reshape(len(rows), 3)) if name.startswith('gravity') "
        "else src.take(rows).cast(field.type))")],
      PAIR_CAMERA_TESTS),
    # --- overlap as fractions in the pair rows, --overlap-by fraction (issue 18, item 4) ---
    m("pair-overlap-fractions-swapped", "a pair row's overlap12 is the share of view 2 inside view 1 (and 21 the reverse)",
      [('o12[rows], o21[rows] = pair_overlaps(c1, c2, r_all[rows], method=method)',
        'o21[rows], o12[rows] = pair_overlaps(c1, c2, r_all[rows], method=method)')], PAIR_OVERLAP_TESTS),
    m("pair-overlap-none-strict", "--overlap-by fraction: none only below T_none, so the default T_none = 0 gives none no pair",
      [("np.where(hi <= none, codes[2], codes[1])", "np.where(hi < none, codes[2], codes[1])")], PAIR_OVERLAP_TESTS),
    # --- the angle-balanced mix (issue 18, item 5) ---
    m("angle-mix-no-redistribution", "--overlap-mix angle:W: every bin keeps total / bins, the short bins' shortfall lost",
      [("    return np.minimum(avail, lo)\n", "    return np.minimum(avail, total // max(1, len(avail)))\n")],
      ANGLE_MIX_TESTS),
    m("angle-mix-bins-of-360", "--overlap-mix angle:W: the cuts' angle bins span [0, 360], twice their width",
      [("np.floor(a * (bins / 180.0))", "np.floor(a * (bins / 360.0))")], ANGLE_MIX_TESTS),
]


# --- the working tree, copied ---

def tree_files(root: Path) -> list[str]:
    """The checkout's files (tracked and untracked, not ignored), relative to `root`."""
    try:
        out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=root,
                             capture_output=True, check=True).stdout
        return [f for f in out.decode().split("\0") if f and (root / f).is_file()]
    except (OSError, subprocess.CalledProcessError):
        skip = re.compile(r"(^|/)(\.git|\.venv|__pycache__|\.pytest_cache|demo-out[^/]*)(/|$)")
        return [str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and not skip.search(str(p.relative_to(root)))]


def copy_tree(root: Path, dest: Path, files: list[str]) -> None:
    for f in files:
        (dest / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / f, dest / f)


def locate(root: Path, files: list[str], code: str) -> tuple[str | None, int]:
    """(file, total count) of `code` in the package's Python files."""
    where, count = None, 0
    for f in files:
        if f.startswith(PACKAGE + "/") and f.endswith(".py"):
            n = (root / f).read_text().count(code)
            if n:
                where, count = f, count + n
    return where, count


def apply(root: Path, files: list[str], mutant: Mutant) -> str | None:
    """Apply the mutant's edits (or its first variant found) under `root`; the problem as a line, or None."""
    problem = None
    for edits in (mutant.edits, *mutant.variants):
        found = [locate(root, files, code) for code, _ in edits]
        bad = [(code, n) for (code, _), (_, n) in zip(edits, found) if n != 1]
        if bad:
            problem = problem or f"TARGET NOT FOUND: {bad[0][0]!r} occurs {bad[0][1]} times in {PACKAGE}/"
            continue
        for (code, new), (where, _) in zip(edits, found):
            p = root / where
            p.write_text(p.read_text().replace(code, new))
        return None
    return problem


# --- running ---

@dataclass
class Outcome:
    mutant: Mutant
    verdict: str
    detail: str
    seconds: float
    where: str = ""


def pytest_cmd(tests: list[str], every: bool = False) -> list[str]:
    return [sys.executable, "-m", "pytest", *([] if every else ["-x"]), "-q", "-rf", "-p", "no:cacheprovider", *tests]


def run_tests(copy: Path, tests: list[str], timeout: float, every: bool = False) -> tuple[int | None, str]:
    env = dict(os.environ, PYTHONPATH=str(copy), PYTHONDONTWRITEBYTECODE="1")
    try:
        r = subprocess.run(pytest_cmd(tests, every), cwd=copy, env=env, capture_output=True, text=True,
                           timeout=timeout)
    except subprocess.TimeoutExpired:
        return None, f"timed out after {timeout:.0f} s"
    return r.returncode, r.stdout + r.stderr


def failures(output: str) -> list[str]:
    """The failed tests' ids, in the order pytest's summary lists them."""
    return [line.split(" - ")[0].split(" ", 1)[1] for line in output.splitlines()
            if line.startswith(("FAILED ", "ERROR "))]


def first_failure(output: str) -> str:
    failed = failures(output)
    if failed:
        return failed[0]
    lines = [ln for ln in output.splitlines() if ln.strip()]
    return lines[-1] if lines else "(no output)"


def caught_by(output: str) -> str:
    """'N failed: test_a (x3), test_b' over test functions (parameters folded)."""
    failed = failures(output)
    counts: dict[str, int] = {}
    for t in failed:
        name = t.split("::")[-1].split("[")[0]
        counts[name] = counts.get(name, 0) + 1
    return f"{len(failed)} failed: " + ", ".join(f"{k} (x{v})" if v > 1 else k for k, v in counts.items())


def selected_tests(copy: Path, mutant: Mutant, full: bool) -> list[str]:
    if full:
        return ["tests"]
    present = [t for t in mutant.tests if (copy / t.split("::")[0]).is_file()]  # a file or one test of it
    return present or ["tests"]  # the owning files moved: the whole suite


def check_import(copy: Path) -> None:
    """The copy's datagen is the one imported (not an installed one)."""
    env = dict(os.environ, PYTHONPATH=str(copy))
    r = subprocess.run([sys.executable, "-c", f"import {PACKAGE}; print({PACKAGE}.__file__)"], cwd=copy, env=env,
                       capture_output=True, text=True)
    got = Path(r.stdout.strip()).resolve() if r.returncode == 0 else None
    if got is None or copy.resolve() not in got.parents:
        sys.exit(f"mutants: the copy's {PACKAGE} is not the one imported ({r.stdout.strip() or r.stderr.strip()})")


def run_mutant(mutant: Mutant, tree: Path, files: list[str], full: bool, timeout: float,
               every: bool = False) -> Outcome:
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix=f"mutant-{mutant.name}-") as tmp:
        copy = Path(tmp) / "repo"
        copy_tree(tree, copy, files)
        problem = apply(copy, files, mutant)
        if problem:
            return Outcome(mutant, "TARGET NOT FOUND", problem, time.perf_counter() - t0)
        tests = selected_tests(copy, mutant, full)
        rc, out = run_tests(copy, tests, timeout, every)
        where = ", ".join(Path(t).name for t in tests)
    dt = time.perf_counter() - t0
    if rc is None:
        return Outcome(mutant, "KILLED", out, dt, where)
    if rc == 0 and mutant.equivalent:
        return Outcome(mutant, "EQUIVALENT", mutant.equivalent, dt, where)
    if rc == 0:
        return Outcome(mutant, "SURVIVED", "every test passed", dt, where)
    if rc == 1:
        return Outcome(mutant, "KILLED", caught_by(out) if every else first_failure(out), dt, where)
    return Outcome(mutant, "ERROR", f"pytest exit {rc}: {first_failure(out)}", dt, where)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="mutants to run (default: all)")
    ap.add_argument("--full", action="store_true", help="run the whole suite per mutant, not the owning files")
    ap.add_argument("--all", action="store_true", help="run past the first failure; name every test that fails")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per mutant")
    ap.add_argument("--no-baseline", action="store_true", help="skip the unmutated run")
    ap.add_argument("--tree", type=Path, default=ROOT, help="the checkout to mutate (default: this one)")
    ap.add_argument("--list", action="store_true")
    args = ap.parse_args()
    chosen = [mu for mu in MUTANTS if not args.names or mu.name in args.names]
    unknown = set(args.names) - {mu.name for mu in MUTANTS}
    if unknown:
        sys.exit(f"mutants: no mutant named {', '.join(sorted(unknown))} (see --list)")
    if args.list:
        for mu in MUTANTS:
            print(f"{mu.name:30s} {mu.mistake}")
        return 0
    tree = args.tree.resolve()
    files = tree_files(tree)
    with tempfile.TemporaryDirectory(prefix="mutant-baseline-") as tmp:
        copy = Path(tmp) / "repo"
        copy_tree(tree, copy, files)
        check_import(copy)
        if not args.no_baseline:
            tests = sorted({t for mu in chosen for t in selected_tests(copy, mu, args.full)})
            rc, out = run_tests(copy, tests, args.timeout * 2)
            if rc != 0:
                print(out[-3000:])
                sys.exit(f"mutants: the unmutated tree fails its own tests ({first_failure(out or '')}); "
                         "fix that first")
            print(f"baseline: {len(tests)} test file(s) pass unmutated")
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        outcomes = []
        for o in pool.map(lambda mu: run_mutant(mu, tree, files, args.full, args.timeout, args.all), chosen):
            print(f"{o.verdict:16s} {o.mutant.name:30s} {o.seconds:6.1f} s  {o.detail}", flush=True)
            outcomes.append(o)
    print("\n| mutant | mistake | verdict | tests run | caught by |")
    print("|---|---|---|---|---|")
    for o in outcomes:
        print(f"| {o.mutant.name} | {o.mutant.mistake} | {o.verdict} | {o.where} | {o.detail} |")
    bad = [o for o in outcomes if o.verdict not in ("KILLED", "EQUIVALENT")]
    n_eq = sum(o.verdict == "EQUIVALENT" for o in outcomes)
    print(f"\n{len(outcomes) - len(bad) - n_eq} of {len(outcomes)} mutants killed, {n_eq} equivalent" +
          (": " + ", ".join(f"{o.mutant.name} ({o.verdict})" for o in bad) if bad else ""))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
