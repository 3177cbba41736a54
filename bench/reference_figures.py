"""The figures behind tests/test_perspective.py's tolerances: the renderer against the float64
reference renderer (tests/reference_renderer.py), measured on the correct code.

    .venv/bin/python bench/reference_figures.py [--panoramas DIR]

Prints, per crop kind, the worst PSNR and the worst sub-pixel registration shift over the
views the tests use (sample panoramas, the textured synthetic panorama in both source
layouts), the worst sampled-direction error and the marker centroid errors. The tests' bounds
are set at 2-3x these.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import reference_renderer as ref  # noqa: E402
import test_perspective as tp  # noqa: E402
from conftest import SAMPLE_PANORAMAS  # noqa: E402
from datagen.sources.panorama import read_panorama  # noqa: E402
from datagen.views import perspective  # noqa: E402
from datagen.views.perspective import PanoramaSampler  # noqa: E402


def layouts():
    """Both source layouts, as the tests' `source_mode` fixture sets them."""
    wide = perspective.WIDE_MAX_WIDTH
    for name, value in (("wide", wide), ("one-turn", 0)):
        perspective.WIDE_MAX_WIDTH = value
        yield name
    perspective.WIDE_MAX_WIDTH = wide


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--panoramas", type=Path, default=SAMPLE_PANORAMAS)
    args = ap.parse_args()
    files = sorted(args.panoramas.glob("*.jpg"))
    print(f"sample panoramas: {len(files)} in {args.panoramas}")
    for crop, ((w, h, fov), views, min_psnr, max_shift) in tp.SAMPLE_CROPS.items():
        got = [r for f in files for r in tp.compare_with_reference(read_panorama(f), w, h, fov, views)]
        print(f"  {crop:14s} {len(got):3d} crops: PSNR >= {min(p for p, _ in got):.2f} dB (test: {min_psnr}), "
              f"shift <= {max(s for _, s in got):.4f} px (test: {max_shift})")
    tex = ref.textured_panorama()
    print("textured synthetic panorama, both source layouts:")
    for crop, ((w, h, fov), min_psnr, max_shift) in tp.TEXTURED_CROPS.items():
        views = list(ref.random_views(12, 5))
        got = [r for _ in layouts() for r in tp.compare_with_reference(tex, w, h, fov, views)]
        print(f"  {crop:14s} {len(got):3d} crops: PSNR >= {min(p for p, _ in got):.2f} dB (test: {min_psnr}), "
              f"shift <= {max(s for _, s in got):.4f} px (test: {max_shift})")
    cal = [ref.registration(ref.render(tex, *v, heading_deg=t[0], pano_pitch_deg=t[1], pano_roll_deg=t[2]),
                            ref.render(tex, *v, centre=0.75, heading_deg=t[0], pano_pitch_deg=t[1],
                                       pano_roll_deg=t[2]))
           for v, t in ref.random_views(8, 7)]
    print(f"  known -0.25 px shift read within {max(max(abs(x + 0.25), abs(y + 0.25)) for x, y in cal):.4f} px")
    print("sampled directions vs reference rays (level px), worst over 40 views:")
    for mark in tp.test_sampled_directions_match_the_reference_rays.pytestmark:
        if mark.name != "parametrize":
            continue
        for width, height, fov, pano_width, _, tol in mark.args[1]:
            worst = {}
            for name in layouts():
                s = PanoramaSampler(ref.direction_panorama(pano_width), width, height, fov)
                worst[name] = max(ref.sampled_direction_error_px(s, v, p) for v, p in ref.random_views(40, 3))
            print(f"  {width}x{height} fov {fov:g} from {pano_width}: " +
                  ", ".join(f"{k} {v:.4f}" for k, v in worst.items()) + f" (test: {tol})")
    conv, ora = [], []
    for params in tp.KNOWN_POINTS:
        marker, (yaw, pitch, roll), (heading, pp, pr) = params
        img = tp.marker_panorama(*marker)
        kw = dict(heading_deg=heading, pano_pitch_deg=pp, pano_roll_deg=pr)
        got = tp.centroid(PanoramaSampler(img, tp.SIZE, tp.SIZE, tp.FOV).render(yaw, pitch, roll, **kw))
        conv.append(math.dist(got, tp.expected_pixel(*marker, yaw, pitch, roll, heading, pp, pr)))
        ora.append(math.dist(got, tp.centroid(ref.render(img, yaw, pitch, roll, **kw))))
    print(f"markers: <= {max(conv):.4f} px from the conventions (test: {tp.MARKER_TOL}), "
          f"<= {max(ora):.4f} px from the reference's crop (test: {tp.MARKER_REF_TOL})")


if __name__ == "__main__":
    main()
