"""The reduced encoder option (width) and the `make learn` summary writer (bench/learn.py)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from datagen import geometry as geo
from datagen.model import count_parameters
from datagen.model.checkpoint import build_model
from datagen.model.model import RotationModel, rotation_loss

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_learn", ROOT / "bench" / "learn.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _conv_widths(model):
    return [m.out_channels for m in model.encoder.modules() if isinstance(m, torch.nn.Conv2d)]


@pytest.mark.parametrize("width", [0.25, 0.125])
def test_reduced_model_builds_trains_and_is_smaller(width):
    torch.manual_seed(0)
    full = RotationModel(64, skips=True)
    small = build_model({"image_size": 64, "skips": True, "width": width})
    assert small.config["width"] == width and full.config["width"] == 1.0
    # Every encoder conv narrower except the output projection: same feature width, same volume and heads.
    fw, sw = _conv_widths(full), _conv_widths(small)
    assert len(fw) == len(sw) and fw[-1] == sw[-1] == 32
    assert all(s == max(4, round(f * width)) for f, s in zip(fw[:-1], sw[:-1]))
    heads_full = sum(count_parameters(h) for h in full.heads.values())
    assert sum(count_parameters(h) for h in small.heads.values()) == heads_full
    assert count_parameters(small.encoder) < 0.1 * count_parameters(full.encoder)
    assert count_parameters(small) < count_parameters(full)

    b = 4
    x1, x2 = torch.randn(b, 3, 64, 64), torch.randn(b, 3, 64, 64)
    out = small(x1, x2)
    assert {k: tuple(v.shape) for k, v in out.items()} == {k: (b, 360) for k in ("rel_yaw", "pitch1", "pitch2")}
    batch = {f"{k}_bin": torch.randint(0, 360, (b,)) for k in out}
    loss, _ = rotation_loss(out, batch)
    loss.backward()
    grads = [p.grad for p in small.encoder.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


def test_default_is_the_reference_and_width_is_checked():
    assert build_model({"image_size": 64}).config["width"] == 1.0
    assert count_parameters(build_model({"image_size": 64})) == count_parameters(RotationModel(64))
    for bad in (0, -0.5, 1.5):
        with pytest.raises(ValueError, match="width"):
            RotationModel(64, width=bad)


def _fake_table(n, med):
    """An evaluation table with one median per metric and class (as evaluate.metrics_table writes)."""
    cls = {"large": (n, med), "small": (n + 1, med + 10), "none": (n + 2, med + 20)}
    t = {m: {c: {"n": k, "mean": v + 1, "median": v + j, "within_10": 0.5} for c, (k, v) in cls.items()}
         for j, m in enumerate(("rotation", "rel_yaw", "pitch1", "pitch2"))}
    for m in t.values():
        m["all"] = {"n": 3 * n + 3, "mean": 0.0, "median": 0.0, "within_10": 0.0}
    return t


def test_learn_summary_has_the_documented_keys():
    bench = _bench()
    tables = {name: _fake_table(5 + i, 10.0 * i) for i, name in enumerate(("trained", "constant", "swapped", "negated"))}
    s = bench.learn_summary(tables)
    assert set(s) == {"trained", "constant", "swapped", "negated"}
    for i, name in enumerate(("trained", "constant", "swapped", "negated")):
        assert set(s[name]) == {"large", "small", "none"}
        for c, (dn, dm) in {"large": (0, 0), "small": (1, 10), "none": (2, 20)}.items():
            row = s[name][c]
            assert set(row) == {"n", "rotation_median", "rel_yaw_median", "pitch1_median", "pitch2_median"}
            assert row["n"] == 5 + i + dn
            base = 10.0 * i + dm
            assert [row[k] for k in ("rotation_median", "rel_yaw_median", "pitch1_median", "pitch2_median")] == \
                [base, base + 1, base + 2, base + 3]
    lines = bench.summary_lines(s)
    assert len(lines) == 2 + 4 * 3 and lines[2].startswith("| trained | large | 5 |")


def test_heldout_rule_and_dev_split_are_disjoint():
    bench = _bench()
    held = bench.heldout_scenes("interior", 20, 2, 0)
    dev = bench.heldout_scenes("interior", 20, 2, 0, offset=1)
    assert held == sorted(["interior", "synth_room_0_18", "synth_room_0_19", "synth_street_0_18", "synth_street_0_19"])
    assert dev == sorted(["synth_room_0_16", "synth_room_0_17", "synth_street_0_16", "synth_street_0_17"])


def test_twin_faults():
    bench = _bench()
    yaw = np.array([-179.5, -30.5, 0.5, 44.5, 179.5])
    batch = {"img1": torch.arange(5.0).view(5, 1), "img2": torch.arange(5.0).view(5, 1) + 10,
             "rel_yaw_bin": torch.as_tensor(geo.angle_to_bin(yaw))}
    rolled = next(iter(bench.Twin([batch], "roll_img2")))
    assert rolled["img2"].flatten().tolist() == [14, 10, 11, 12, 13]
    assert torch.equal(rolled["img1"], batch["img1"]) and torch.equal(rolled["rel_yaw_bin"], batch["rel_yaw_bin"])
    neg = next(iter(bench.Twin([batch], "negate_yaw")))
    assert np.allclose(geo.bin_to_angle(neg["rel_yaw_bin"].numpy()), -yaw)
    assert torch.equal(neg["img2"], batch["img2"])
