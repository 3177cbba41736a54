import json

import numpy as np
import pytest
import torch

from datagen import DatagenError
from datagen import geometry as geo
from datagen.training.evaluate import (constant_table, decode_logits, evaluate_model, metrics_table, predict,
                              render_table, table_from_logits)
from datagen.model import RotationModel


def peaked(best_deg, runner_deg=None, runner_gap=9.0):
    """360 logits whose argmax is the bin of best_deg; the runner-up `runner_gap` below it."""
    z = np.zeros(360)
    b = geo.angle_to_bin(best_deg)
    z[b] = 10.0
    r = geo.angle_to_bin(runner_deg if runner_deg is not None else best_deg + 180.0)
    z[r] = 10.0 - runner_gap
    return z


# (true rel_yaw, pitch1, pitch2), overlap, predicted (yaw, p1, p2), the yaw head's runner-up (gap 2)
CASES = [
    ((10.5, 0.5, 0.5), 0, (10.5, 0.5, 0.5), 11.5),
    ((20.5, 0.5, 0.5), 0, (35.5, 0.5, 0.5), 36.5),
    ((60.5, 0.5, 0.5), 1, (55.5, 0.5, 0.5), 60.5),
    ((120.5, 0.5, 0.5), 2, (-59.5, 0.5, 0.5), -58.5),
    ((150.5, 0.5, 0.5), 2, (145.5, 0.5, 0.5), 140.5),
    ((0.0, 20.5, 20.5), 0, (-0.5, 10.5, 10.5), 0.5),
]


def hand_made():
    true = np.array([c[0] for c in CASES])
    overlap = np.array([c[1] for c in CASES])
    logits = {"rel_yaw": np.stack([peaked(c[2][0], c[3], 2.0) for c in CASES]),
              "pitch1": np.stack([peaked(c[2][1]) for c in CASES]),
              "pitch2": np.stack([peaked(c[2][2]) for c in CASES])}
    true_R = geo.rotation_from_labels(true[:, 0], true[:, 1], true[:, 2])
    return logits, true_R, overlap, true


def test_decode_gives_argmax_bin_centres_and_joint_runner_up():
    logits, *_ = hand_made()
    d = decode_logits(logits)
    np.testing.assert_allclose(d["angles"], [c[2] for c in CASES])
    # the second most likely triple swaps only the head with the smallest gap (here: yaw)
    np.testing.assert_allclose(d["angles2"], [(c[3], *c[2][1:]) for c in CASES])
    np.testing.assert_allclose(d["R"], geo.rotation_from_labels(*np.array([c[2] for c in CASES]).T), atol=1e-12)


def test_table_of_hand_made_predictions():
    # Pure yaw differences under a shared pitch are rotations by exactly that angle, so the geodesic
    # errors are known: [0, 15, 5, 180, 5, 0.5]; case 6 (true R = I) is a 0.5 deg yaw under pitch 10.5.
    logits, true_R, overlap, true = hand_made()
    t = table_from_logits(logits, true_R, overlap, true_angles=true)
    r = t["rotation"]
    assert t["n"] == 6
    assert r["large"]["n"] == 3 and r["small"]["n"] == 1 and r["none"]["n"] == 2 and r["all"]["n"] == 6
    assert r["large"]["mean"] == pytest.approx((0 + 15 + 0.5) / 3, abs=1e-6)
    assert r["large"]["median"] == pytest.approx(0.5, abs=1e-6)
    assert r["large"]["within_10"] == pytest.approx(2 / 3)
    assert r["small"] == pytest.approx({"n": 1, "mean": 5.0, "median": 5.0, "within_10": 1.0})
    assert r["none"]["mean"] == pytest.approx((180 + 5) / 2, abs=1e-4)
    assert r["none"]["within_10"] == 0.5
    assert r["all"]["mean"] == pytest.approx(205.5 / 6, abs=1e-4)
    assert r["all"]["median"] == pytest.approx(5.0, abs=1e-6)
    assert r["all"]["within_10"] == pytest.approx(4 / 6)
    # top-2: min over the two most likely triples -> [0, 15, 0, 179, 5, 0.5]
    t2 = t["rotation_top2"]
    assert t2["small"]["mean"] == pytest.approx(0.0, abs=1e-5)
    assert t2["none"]["mean"] == pytest.approx((179 + 5) / 2, abs=1e-4)
    assert t2["all"]["mean"] == pytest.approx(199.5 / 6, abs=1e-4)
    # per-angle errors: yaw as the rotation; pitches wrong by 10 only in case 6 (where R is nearly right)
    assert t["rel_yaw"]["all"]["mean"] == pytest.approx(205.5 / 6, abs=1e-9)
    assert t["pitch1"]["large"]["mean"] == pytest.approx(10 / 3)
    assert t["pitch2"]["all"]["median"] == 0.0
    assert t["pitch1"]["all"]["within_10"] == 1.0
    json.dumps(t)  # JSON-ready


def test_empty_class_and_constant_predictor():
    R = geo.rotation_from_labels(np.array([30.0, -20.0]), np.zeros(2), np.zeros(2))
    t = metrics_table(R, R, ["large", "large"])
    assert t["rotation"]["none"] == {"n": 0, "mean": None, "median": None, "within_10": None}
    assert t["rotation"]["large"]["mean"] == pytest.approx(0.0, abs=1e-5)
    c = constant_table(R, ["large", "large"], np.array([[30.0, 0, 0], [-20.0, 0, 0]]))
    assert c["rotation"]["all"]["mean"] == pytest.approx(25.0)
    assert c["rel_yaw"]["all"]["median"] == pytest.approx(25.0)
    with pytest.raises(DatagenError, match="overlap class"):
        metrics_table(R, R, ["big", "large"])
    with pytest.raises(DatagenError, match="shapes"):
        metrics_table(R, R[:1], [0, 0])
    assert render_table(t).row_count == 3  # rotation rows only: no top-2 or angle inputs given


def test_predict_keeps_each_pair_once():
    torch.manual_seed(0)
    model = RotationModel(64, width=0.125)  # the reduced-width encoder: plumbing
    g = torch.Generator().manual_seed(1)

    def batch(ids):
        n = len(ids)
        return {"img1": torch.randn(n, 3, 64, 64, generator=g), "img2": torch.randn(n, 3, 64, 64, generator=g),
                "rel_yaw_bin": torch.full((n,), 2), "pitch1_bin": torch.full((n,), 180),
                "pitch2_bin": torch.full((n,), 180), "rotation": torch.eye(3).repeat(n, 1, 1),
                "overlap": torch.zeros(n, dtype=torch.int64), "pair_id": ids}

    # a padded last batch repeats the first pairs
    p = predict(model, [batch(["a", "b", "a"]), batch(["c", "a"])])
    assert p["pair_id"] == ["a", "b", "c"] and p["rel_yaw"].shape == (3, 360)
    batches = [batch(["a", "b"]), batch(["c", "a"])]
    seen = predict(model, [dict(b) for b in batches])
    t = evaluate_model(model, None, loader=[dict(b) for b in batches], baselines=True)
    assert t["n"] == 3 and t["constant"]["rotation"]["all"]["mean"] == pytest.approx(0.0, abs=1e-5)
    # true angles fall back to the label bins' centres: (-177.5, 0.5, 0.5), a yaw beside the seam so
    # the errors must wrap; each head's error, worked out here from the argmax bin (bin b's centre
    # is b - 179.5 degrees), once per pair
    for head, true in (("rel_yaw", -177.5), ("pitch1", 0.5), ("pitch2", 0.5)):
        pred = seen[head].argmax(1) - 179.5
        err = np.abs((pred - true + 180.0) % 360.0 - 180.0)
        assert t[head]["all"]["n"] == 3
        assert t[head]["all"]["mean"] == pytest.approx(err.mean(), abs=1e-9), head
        assert t[head]["all"]["median"] == pytest.approx(np.median(err), abs=1e-9), head


def test_true_angles_come_from_a_version_checked_pairs_table(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from datagen.training.evaluate import true_angles_for
    from datagen.shards.manifest import write_table
    table = pa.table({"pair_id": ["a", "b"], "rel_yaw_deg": [12.25, -170.5], "pitch1_deg": [3.5, -7.0],
                      "pitch2_deg": [0.125, 20.0]})
    bins = np.array([[0, 1, 2], [3, 4, 5]])
    part = tmp_path / "pairs.parquet" / "part-00000.parquet"  # a folder of parts (manifests/pairs.md)
    part.parent.mkdir()
    pq.write_table(table, part)  # no format version: refused, not trusted
    with pytest.raises(DatagenError, match="not a datagen manifest"):
        true_angles_for(tmp_path, ["b", "a"], bins)
    write_table(part, table, kind="views")
    with pytest.raises(DatagenError, match="expected pairs"):
        true_angles_for(tmp_path, ["b", "a"], bins)
    write_table(part, table, kind="pairs")
    np.testing.assert_array_equal(true_angles_for(tmp_path, ["b", "a"], bins),
                                  [[-170.5, -7.0, 20.0], [12.25, 3.5, 0.125]])
    # a pair the table lacks: the label bins' centres (bin k covers [-180 + k, -179 + k))
    np.testing.assert_array_equal(true_angles_for(tmp_path, ["a", "z"], bins),
                                  [[-179.5, -178.5, -177.5], [-176.5, -175.5, -174.5]])


# --- methods side by side, error-vs-angle plot ---

def two_methods():
    """Hand-made per-group errors of a model and a SIFT table (successes only), as metrics_table gives."""
    def row(errs):
        e = np.asarray(errs, float)
        return {"n": len(e), "mean": float(e.mean()) if len(e) else None,
                "median": float(np.median(e)) if len(e) else None,
                "within_10": float((e <= 10).mean()) if len(e) else None}
    model = {"rotation": {"large": row([1, 2, 30]), "small": row([5, 50]), "none": row([100, 9]),
                          "all": row([1, 2, 30, 5, 50, 100, 9])}}
    sift = {"rotation": {"large": row([0.5, 1.5]), "small": row([]), "none": row([]), "all": row([0.5, 1.5])},
            "counts": {"large": {"success": 2, "failure": 1}, "small": {"success": 0, "failure": 2},
                       "none": {"success": 0, "failure": 2}, "all": {"success": 2, "failure": 5}}}
    return model, sift


def test_comparison_table_markdown_and_json(tmp_path):
    from datagen.training.evaluate import comparison_table, write_comparison
    model, sift = two_methods()
    comp = comparison_table({"model": model, "sift": sift})
    assert comp["methods"] == ["model", "sift"]
    assert comp["groups"]["large"]["model"] == {"n": 3, "mean": 11.0, "median": 2.0, "within_10": 2 / 3}
    assert comp["groups"]["large"]["sift"]["attempted"] == 3 and comp["groups"]["small"]["sift"]["median"] is None
    assert "attempted" not in comp["groups"]["all"]["model"]
    write_comparison({"model": model, "sift": sift}, tmp_path / "cmp.md")
    assert json.loads((tmp_path / "cmp.json").read_text()) == json.loads(json.dumps(comp))
    rows = {ln.split("|")[1].strip(): [c.strip() for c in ln.strip().strip("|").split("|")]
            for ln in (tmp_path / "cmp.md").read_text().splitlines() if ln.startswith("| ") and "overlap" not in ln}
    assert set(rows) == {"large", "small", "none", "all"}
    assert rows["large"][1:] == ["3", "11.00", "2.00", "66.7%", "2/3", "1.00", "1.00", "100.0%"]
    assert rows["small"][5:] == ["0/2", "-", "-", "-"]
    with pytest.raises(DatagenError, match="no 'rel_yaw' rows"):
        comparison_table({"model": model}, metric="rel_yaw")


def test_error_curves_png(tmp_path):
    import cv2

    from datagen.training.evaluate import error_curve, plot_error_curves
    g = np.random.default_rng(0)
    angle = g.uniform(0, 180, 300)
    model = {"angle_deg": angle, "error_deg": angle / 10}      # error grows with the angle
    sift = {"angle_deg": angle[:100] / 4, "error_deg": np.full(100, 2.0)}
    curve = error_curve(angle, angle / 10, bin_deg=30)
    assert [c[0] for c in curve] == [15, 45, 75, 105, 135, 165] and sum(c[2] for c in curve) == 300
    assert all(abs(m - x / 10) < 1.6 for x, m, _ in curve)  # median of a/10 over a 30-degree bin
    path = plot_error_curves({"model": model, "sift": sift}, tmp_path / "curves.png", size=(640, 400))
    img = cv2.imread(path)
    assert img.shape == (400, 640, 3)
    non_white = (img < 250).any(axis=2).mean()
    assert 0.01 < non_white < 0.5  # axes, text and two curves; not blank, not filled
    # Both curve colours are drawn (BGR, within anti-aliasing).
    for colour in ((200, 90, 30), (40, 140, 240)):
        assert (np.abs(img.astype(int) - colour).sum(axis=2) < 30).sum() > 50
