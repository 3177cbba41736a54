"""Per-view distributions (datagen.views.distributions) and a panorama's draws (datagen.views.draws):
the grammar and its one-line errors, the samples' laws, and the streams (one per parameter, keyed by
the panorama: nothing else moves them)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from datagen import DatagenError
from datagen.runtime import seeding
from datagen.views.distributions import Dist, parse_dist
from datagen.views.draws import ViewSpec, draw_views
from datagen.views.inputs import check_params
from datagen.views.samples import draw_views as legacy_draw_views


def rng(seed=0):
    return np.random.default_rng(seed)


def test_grammar_and_canonical_text():
    cases = {"90": ("constant", "90"), 45.5: ("constant", "45.5"), "uniform:-45:45": ("uniform", "uniform:-45:45"),
             "uniform:3:3": ("constant", "3"), "normal:0:10": ("normal", "normal:0:10:-30:30"),
             "normal:0:0.07:-0.3:0.3": ("normal", "normal:0:0.07:-0.3:0.3"),
             "choice:4/3,16/9": ("choice", "choice:1.3333333333333333,1.7777777777777777"),
             "choice:1,2,3:1,1,2": ("choice", "choice:1,2,3:0.25,0.25,0.5"), "grid:0:360": ("grid", "grid:0:360"),
             " Uniform : 1 : 2 ": ("uniform", "uniform:1:2")}
    for spec, (kind, text) in cases.items():
        d = parse_dist(spec, "x")
        assert (d.kind, d.text) == (kind, text)
        assert parse_dist(d.text, "x") == d  # the canonical text parses back to the same distribution


@pytest.mark.parametrize("spec,needle", [
    ("uniform:5:1", "needs a <= b"), ("uniform:1", "takes two numbers"), ("normal:0:-1", "sigma must be > 0"),
    ("normal:0:1:2:1", "lo < hi"), ("choice:", "choice takes"), ("choice:1,2:1", "2 values but 1 weights"),
    ("choice:1,2:0,0", "not all 0"), ("choice:1,2:-1,2", ">= 0"), ("gamma:1:2", "unknown distribution 'gamma'"),
    ("uniform:a:2", "'a' is not a number"), ("1/0", "is not a number"), ("nan", "not finite"), ("", "empty"),
])
def test_bad_specs_are_one_line_errors(spec, needle):
    with pytest.raises(DatagenError) as e:
        parse_dist(spec, "roll")
    assert needle in str(e.value) and str(e.value).startswith("roll") and "\n" not in str(e.value)


def test_ranges_are_checked_on_the_whole_support():
    with pytest.raises(DatagenError, match=r"pitch uniform:-95:0: values in \[-95, 0\] reach outside \[-90, 90\]"):
        parse_dist("uniform:-95:0", "pitch", lo=-90, hi=90)
    with pytest.raises(DatagenError, match="140, 200.*normal:mu:sigma:lo:hi"):  # 3 sigma passes 180
        check_params(**base(), roll="normal:170:10")
    assert parse_dist("normal:170:10:160:180", "roll", lo=-180, hi=180).support == (160.0, 180.0)
    with pytest.raises(DatagenError, match="outside"):
        parse_dist("choice:0.5,2", "aspect", lo=1.0)


def test_samples_follow_their_laws():
    n = 20000
    u = parse_dist("uniform:-45:45", "x").sample(rng(1), n)
    assert u.min() >= -45 and u.max() < 45 and stats.kstest(u, "uniform", args=(-45, 90)).pvalue > 1e-3
    g = parse_dist("normal:0:0.07:-0.3:0.3", "x").sample(rng(2), n)
    assert g.min() >= -0.3 and g.max() <= 0.3
    assert stats.kstest(g, stats.truncnorm(-0.3 / 0.07, 0.3 / 0.07, 0, 0.07).cdf).pvalue > 1e-3
    t = parse_dist("normal:10:5:8:30", "x").sample(rng(3), n)  # mu near an end: a one-sided truncation
    assert t.min() >= 8 and stats.kstest(t, stats.truncnorm(-0.4, 4, 10, 5).cdf).pvalue > 1e-3
    c = parse_dist("choice:1,2,3:1,1,2", "x").sample(rng(4), n)
    counts = np.array([(c == v).sum() for v in (1, 2, 3)])
    assert stats.chisquare(counts, n * np.array([0.25, 0.25, 0.5])).pvalue > 1e-3
    assert parse_dist("grid:0:360", "x").sample(rng(), 16).tolist() == [22.5 * k for k in range(16)]


def test_each_sample_takes_exactly_n_draws():
    """Constants and grids take no draw; every other kind takes n uniforms (inverse CDF, no rejection),
    so a stream's later draws do not depend on the values drawn."""
    for spec, draws in (("5", 0), ("grid:0:1", 0), ("uniform:0:1", 1), ("normal:0:1", 1), ("choice:1,2", 1)):
        a, b = rng(9), rng(9)
        parse_dist(spec, "x").sample(a, 100)
        b.uniform(size=100 * draws)
        assert a.uniform() == b.uniform(), spec


def base(**kw):
    return {**dict(views_per_pano=50, size=256, fov=90.0, pitch_min=-30.0, pitch_max=30.0, seed=3, quality=95,
                   panos_per_shard=10), **kw}


def spec_of(**kw):
    return ViewSpec.from_params(check_params(**base(**kw)))


def test_default_views_keep_the_legacy_stream():
    v = draw_views(spec_of(), 3, "interior", 50)
    yaw, pitch = legacy_draw_views(3, "interior", 50, -30.0, 30.0)
    assert np.array_equal(v.yaw, yaw) and np.array_equal(v.pitch, pitch) and not v.roll.any()
    assert len({id(c) for c in v.cameras}) == 1  # one camera shared by every default view
    # pitch as a distribution with the same law draws the same numbers from the same stream
    w = draw_views(spec_of(pitch="uniform:-30:30"), 3, "interior", 50)
    assert np.array_equal(w.pitch, pitch) and np.array_equal(w.yaw, yaw)


def test_streams_are_per_parameter_and_per_panorama():
    full = dict(roll="uniform:-45:45", fov="uniform:40:100", aspect="choice:4/3,16/9", portrait=0.5,
                lens="radial", lens_params=["k1=uniform:-0.1:0.1"])
    a = draw_views(spec_of(**full), 3, "city", 40)
    # changing one parameter's law moves none of the others
    b = draw_views(spec_of(**{**full, "roll": "normal:0:5"}), 3, "city", 40)
    assert not np.array_equal(a.roll, b.roll)
    assert np.array_equal(a.yaw, b.yaw) and np.array_equal(a.pitch, b.pitch) and a.cameras == b.cameras
    c = draw_views(spec_of(**{**full, "yaw": "grid:0:360"}), 3, "city", 40)
    assert np.array_equal(a.pitch, c.pitch) and np.array_equal(a.roll, c.roll) and a.cameras == c.cameras
    assert np.allclose(c.yaw, (np.arange(40) * 9.0 + 180) % 360 - 180)
    # another panorama or seed: other draws; the same: the same
    assert draw_views(spec_of(**full), 3, "city", 40).cameras == a.cameras
    assert draw_views(spec_of(**full), 3, "court", 40).cameras != a.cameras
    assert draw_views(spec_of(**full), 4, "city", 40).cameras != a.cameras


def test_cameras_follow_the_drawn_sizes_fovs_and_lens():
    n = 400
    v = draw_views(spec_of(fov="uniform:40:100", fov_axis="long", aspect="choice:256/192,256/128",
                           portrait=0.25, lens="radial", lens_params={"k1": "uniform:-0.1:0.05"}), 3, "p", n)
    sizes = {(c.width, c.height) for c in v.cameras}
    assert sizes == {(256, 192), (192, 256), (256, 128), (128, 256)}
    portrait = np.array([c.height > c.width for c in v.cameras])
    assert abs(portrait.mean() - 0.25) < 4 * math.sqrt(0.25 * 0.75 / n)
    long_fov = np.array([h if c.width >= c.height else vf for c, h, vf in zip(v.cameras, v.hfov, v.vfov)])
    assert long_fov.min() >= 40 and long_fov.max() < 100
    for c, h, vf in zip(v.cameras, v.hfov, v.vfov):  # the recorded fovs are the camera's
        assert c.hfov_deg == pytest.approx(h, abs=1e-9) and c.vfov_deg == pytest.approx(vf, abs=1e-9)
        assert c.model == "radial" and -0.1 <= c.params[0] < 0.05 and c.params[1] == 0.0


def test_k1_hat_and_shrink_follow_geocalib():
    """k1 = k1_hat * f / height with f the pinhole focal length of the drawn vfov; where a corner would
    pass the fold, f is raised so the corner (half the size from the centre) sits on it."""
    spec = spec_of(fov="uniform:20:105", fov_axis="vertical", fov_kind="focal", lens="radial",
                   lens_params=["k1_hat=normal:0:0.07:-0.3:0.3"], lens_fit="shrink", size=640)
    v = draw_views(spec, 0, "pano", 300)
    stream = lambda tag: seeding.generator(0, seeding.name_key("pano"), seeding.tag_key(tag))  # noqa: E731
    fov = spec.fov.sample(stream("fov"), 300)
    hat = spec.lens_params[0][1].sample(stream("lens:k1_hat"), 300)
    shrunk = 0
    for c, f_deg, k_hat in zip(v.cameras, fov, hat):
        f0 = 320 / math.tan(math.radians(f_deg) / 2)
        assert c.params[0] == pytest.approx(k_hat * f0 / 640, rel=1e-12)
        corner = math.hypot(320, 320) / c.fx
        assert corner <= c.r_max * (1 + 1e-12) and c.all_pixels_valid()
        if c.fx > f0 * (1 + 1e-12):
            shrunk += 1
            assert corner == pytest.approx(c.r_max, rel=1e-12)  # raised just enough
        else:
            assert c.fx == pytest.approx(f0, rel=1e-15)
    assert 0 < shrunk < 300


def test_bad_view_options_are_one_line_errors():
    for kw, needle in ((dict(fov_axis="diagonal"), "fov-axis 'diagonal'"), (dict(lens="fisheye"), "camera model"),
                       (dict(lens="kb", lens_params=["xi=1"]), "the kb camera takes k1, k2, k3, k4"),
                       (dict(lens="radial", lens_params=["k1"]), "write name=value"),
                       (dict(lens="radial", lens_params=["k1_hat=0.1"]), "needs fov-kind focal"),
                       (dict(lens="radial", fov_kind="focal", lens_params=["k1_hat=0.1", "k1=0.1"]), "give one"),
                       (dict(portrait=1.5), "portrait"), (dict(aspect="choice:1,600"), "under 1 px"),
                       (dict(fov="uniform:100:190"), "pinhole camera's valid field"),
                       (dict(lens="kb", fov=370.0), "outside"),
                       (dict(lens="radial", fov=150.0, lens_params=["k1=uniform:-0.3:0"]), "with k1=-0.3"),
                       (dict(pitch="uniform:-10:10", pitch_min=-45.0), "not both"),
                       (dict(fov_kind="focal", fov="uniform:90:190", lens="kb"), "fov-kind focal needs fov < 180")):
        with pytest.raises(DatagenError) as e:
            check_params(**{**base(), **kw})
        assert needle in str(e.value) and "\n" not in str(e.value), (kw, str(e.value))
    assert isinstance(parse_dist(3, "x"), Dist)
