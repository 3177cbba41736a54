"""Evaluating rotation predictions: the reference table.

For the overlap classes large, small, none and all pairs: the mean and median geodesic error
(degrees) and the share of pairs within 10 degrees (error <= 10, as the reference counts it), for

  rotation       each head's argmax decoded at its bin centre (geometry.bin_to_angle) and turned
                 into R_rel by geometry.rotation_from_labels;
  rotation_top2  the smaller error of the two most likely rotations, where a rotation's
                 likelihood is the product of the three heads' softmax probabilities and the
                 candidates are the 2 x 2 x 2 combinations of each head's two best bins. The most
                 likely is always the argmax triple; the second differs from it in the one head
                 whose runner-up bin is closest in log-probability to its best;
  rel_yaw, pitch1, pitch2   the per-angle absolute wrapped difference |wrap(pred - true)| of the
                 decoded argmax angle against the true angle.

`metrics_table` is pure (numpy in, dict out); `evaluate(run, data)` runs a trained checkpoint over
DATA's test split and writes RUN/eval.json.
"""
from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np
import torch

from datagen import DatagenError, storage
from datagen import geometry as geo
from datagen.model import HEADS
from datagen.model.checkpoint import CHECKPOINT, load_checkpoint, model_from_checkpoint
from datagen.model.device import pick_device
from datagen.shards.layout import PAIRS_PARQUET
from datagen.shards.pairs import overlap_codes, read_pairs

GROUPS = ("large", "small", "none", "all")
WITHIN_DEG = 10.0
METRICS = ("rotation", "rotation_top2", "rel_yaw", "pitch1", "pitch2")
EVAL_JSON = "eval.json"
TRUE_ANGLE_COLUMNS = ("rel_yaw_deg", "pitch1_deg", "pitch2_deg")


def summarize(errors: np.ndarray) -> dict:
    """n, mean, median and share within 10 degrees of a set of errors (None when empty)."""
    e = np.asarray(errors, float)
    if e.size == 0:
        return {"n": 0, "mean": None, "median": None, "within_10": None}
    return {"n": int(e.size), "mean": float(e.mean()), "median": float(np.median(e)),
            "within_10": float((e <= WITHIN_DEG).mean())}


def grouped(errors: np.ndarray, overlap: np.ndarray) -> dict:
    out = {g: summarize(errors[overlap == i]) for i, g in enumerate(GROUPS[:3])}
    out["all"] = summarize(errors)
    return out


def angle_errors(pred_deg, true_deg) -> np.ndarray:
    """Absolute wrapped differences, degrees in [0, 180]."""
    return np.abs(geo.wrap_deg(np.asarray(pred_deg, float) - np.asarray(true_deg, float)))


def metrics_table(pred_R, true_R, overlap, *, pred_R_second=None, pred_angles=None,
                  true_angles=None) -> dict:
    """The evaluation table of predicted against true relative rotations (N, 3, 3).

    overlap: (N,) codes 0/1/2 or names. pred_R_second: the second most likely rotation (N, 3, 3),
    for the top-2 rows. pred_angles / true_angles: (N, 3) rel_yaw, pitch1, pitch2 in degrees, for
    the per-angle rows. Rows without their inputs are left out.
    """
    pred_R, true_R = np.asarray(pred_R, float), np.asarray(true_R, float)
    ov = overlap_codes(overlap)
    if pred_R.shape != true_R.shape or pred_R.shape[1:] != (3, 3) or ov.shape != pred_R.shape[:1]:
        raise DatagenError(f"metrics_table: shapes {pred_R.shape}, {true_R.shape}, {ov.shape} do not match "
                           f"(N, 3, 3), (N, 3, 3), (N,)")
    err = geo.rotation_error_deg(pred_R, true_R)
    table = {"n": int(len(err)), "rotation": grouped(err, ov)}
    if pred_R_second is not None:
        err2 = geo.rotation_error_deg(np.asarray(pred_R_second, float), true_R)
        table["rotation_top2"] = grouped(np.minimum(err, err2), ov)
    if pred_angles is not None and true_angles is not None:
        pa, ta = np.asarray(pred_angles, float), np.asarray(true_angles, float)
        for j, name in enumerate(HEADS):
            table[name] = grouped(angle_errors(pa[:, j], ta[:, j]), ov)
    return table


def decode_logits(logits: Mapping[str, np.ndarray]) -> dict:
    """Argmax and joint top-2 decoding of the three heads' logits (N, 360) each.

    Returns angles (N, 3) and R (N, 3, 3) of the most likely triple, and angles2 / R2 of the second
    most likely (see the module docstring).
    """
    logp = [torch.log_softmax(torch.as_tensor(np.asarray(logits[k], np.float64)), -1).numpy() for k in HEADS]
    n = logp[0].shape[0]
    top = [np.argsort(-lp, axis=1, kind="stable")[:, :2] for lp in logp]       # (N, 2) bins per head
    top_lp = [np.take_along_axis(lp, t, 1) for lp, t in zip(logp, top)]        # (N, 2)
    combos = np.array(list(itertools.product((0, 1), repeat=3)))               # (8, 3), (0,0,0) first
    score = sum(top_lp[j][:, combos[:, j]] for j in range(3))                  # (N, 8)
    order = np.argsort(-score, axis=1, kind="stable")[:, :2]                   # ties: fewer swaps first
    rows = np.arange(n)[:, None]
    bins = np.stack([top[j][rows, combos[order, j]] for j in range(3)], -1)    # (N, 2, 3)
    angles = geo.bin_to_angle(bins)
    R = geo.rotation_from_labels(angles[..., 0], angles[..., 1], angles[..., 2])
    return {"bins": bins[:, 0], "angles": angles[:, 0], "R": R[:, 0],
            "bins2": bins[:, 1], "angles2": angles[:, 1], "R2": R[:, 1]}


def table_from_logits(logits: Mapping[str, np.ndarray], true_R, overlap, true_angles=None) -> dict:
    d = decode_logits(logits)
    return metrics_table(d["R"], true_R, overlap, pred_R_second=d["R2"], pred_angles=d["angles"],
                         true_angles=true_angles)


def constant_table(true_R, overlap, true_angles=None) -> dict:
    """The table of the constant prediction rel_yaw = pitch1 = pitch2 = 0 (R = identity)."""
    n = len(true_R)
    zeros = np.zeros((n, 3))
    R = geo.rotation_from_labels(zeros[:, 0], zeros[:, 1], zeros[:, 2])
    return metrics_table(R, true_R, overlap, pred_angles=zeros if true_angles is not None else None,
                         true_angles=true_angles)


# --- running a model over a split ---

def eval_loader(data, *, split: str = "test", batch_size: int = 50, image_size: int = 128, workers: int = 2):
    """DATA's `split` in manifest order, unshuffled, each pair once (the last batch padded by repeats)."""
    from datagen.loader import PairLoader  # late: the tables above work without the loader's imports
    return PairLoader(data, split=split, batch_size=batch_size, image_size=image_size, shuffle=False,
                      shuffle_buffer=1, seed=0, num_workers=workers, rank=0, world_size=1, ragged="pad")


@torch.no_grad()
def predict(model: torch.nn.Module, batches: Iterable[dict], device: torch.device | str = "cpu") -> dict:
    """Logits and targets over `batches` (loader dicts), each pair once (padding repeats dropped)."""
    model.eval()
    device = torch.device(device)
    seen: set[str] = set()
    out: dict[str, list] = {k: [] for k in (*HEADS, "rotation", "overlap", "pair_id", "bins")}
    for b in batches:
        ids = list(b["pair_id"])
        keep = []
        for i, p in enumerate(ids):  # repeats can sit inside one (padded) batch too
            if p not in seen:
                seen.add(p)
                keep.append(i)
        if not keep:
            continue
        logits = model(b["img1"].to(device), b["img2"].to(device))
        for k in HEADS:
            out[k].append(logits[k].float().cpu().numpy()[keep])
        out["rotation"].append(b["rotation"].numpy()[keep])
        out["overlap"].append(b["overlap"].numpy()[keep])
        out["bins"].append(np.stack([b[f"{k}_bin"].numpy() for k in HEADS], -1)[keep])
        out["pair_id"].extend(ids[i] for i in keep)
    if not out["pair_id"]:
        raise DatagenError("no pairs to evaluate")
    return {k: (v if k == "pair_id" else np.concatenate(v)) for k, v in out.items()}


def true_angles_for(data, pair_ids: list[str], bins: np.ndarray) -> np.ndarray:
    """Exact label angles from DATA/pairs.parquet when present, else the labels' bin centres."""
    path = storage.join(data, PAIRS_PARQUET) if data is not None else None
    if path and storage.exists(path):
        t = read_pairs(data, columns=["pair_id", *TRUE_ANGLE_COLUMNS]).to_pydict()
        index = {p: i for i, p in enumerate(t["pair_id"])}
        if all(p in index for p in pair_ids):
            rows = [index[p] for p in pair_ids]
            return np.stack([np.asarray(t[c], float)[rows] for c in TRUE_ANGLE_COLUMNS], -1)
    return geo.bin_to_angle(bins)


def pair_errors(pred_R, true_R) -> dict:
    """Per pair: the true relative rotation angle and the geodesic error of the prediction (degrees),
    what `plot_error_curves` draws."""
    true_R = np.asarray(true_R, float)
    return {"angle_deg": geo.rotation_error_deg(np.broadcast_to(np.eye(3), true_R.shape), true_R),
            "error_deg": geo.rotation_error_deg(np.asarray(pred_R, float), true_R)}


def evaluate_model(model: torch.nn.Module, data, *, loader=None, split: str = "test", batch_size: int = 50,
                   image_size: int = 128, workers: int = 2, device: str | None = None,
                   baselines: bool = False, per_pair: dict | None = None) -> dict:
    """The table of an in-memory model on DATA's split (optionally with the constant predictor's);
    `per_pair`, a dict, receives pair_errors (and pair_id) of the model's predictions."""
    dev = pick_device(device)
    if loader is None:
        loader = eval_loader(data, split=split, batch_size=batch_size, image_size=image_size, workers=workers)
    p = predict(model.to(dev), loader, dev)
    angles = true_angles_for(data, p["pair_id"], p["bins"])
    logits = {k: p[k] for k in HEADS}
    table = table_from_logits(logits, p["rotation"], p["overlap"], true_angles=angles)
    if per_pair is not None:
        per_pair.update(pair_errors(decode_logits(logits)["R"], p["rotation"]), pair_id=p["pair_id"])
    if baselines:
        table["constant"] = constant_table(p["rotation"], p["overlap"], angles)
    return table


def evaluate(run, data, *, split: str = "test", batch_size: int = 50, workers: int = 2,
             device: str | None = None, json_path=None, loader=None, per_pair: dict | None = None) -> dict:
    """`datagen eval RUN DATA`: the trained model of RUN on DATA's test split; writes RUN/eval.json
    (or json_path) and returns the table (per_pair: see evaluate_model)."""
    path = Path(run) / CHECKPOINT
    state = load_checkpoint(path)
    model = model_from_checkpoint(path, state)
    if device is None and not torch.cuda.is_available():
        torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    table = evaluate_model(model, data, loader=loader, split=split, batch_size=batch_size,
                           image_size=state["config"]["image_size"], workers=workers, device=device,
                           per_pair=per_pair)
    table["run"], table["data"], table["split"], table["step"] = str(run), str(data), split, state["step"]
    storage.write_text(json_path or Path(run) / EVAL_JSON, json.dumps(table, indent=2) + "\n")
    return table


# --- display ---

def _fmt(v, pct=False) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{100 * v:.1f}%" if pct else f"{v:.2f}"


def render_table(table: dict, title: str = "rotation error (degrees)"):
    """A rich Table: one row per metric and statistic, one column per overlap group."""
    from rich.table import Table
    t = Table(title=title)
    t.add_column("metric")
    t.add_column("")
    for g in GROUPS:
        n = table["rotation"][g]["n"]
        t.add_column(f"{g} (n={n})", justify="right")
    for m in (m for m in METRICS if m in table):
        for stat in ("mean", "median", "within_10"):
            t.add_row(m if stat == "mean" else "", {"within_10": "<=10°"}.get(stat, stat),
                      *(_fmt(table[m][g][stat], stat == "within_10") for g in GROUPS))
    return t


# --- several methods side by side (the paper's table) and error-vs-angle curves ---

STATS = ("mean", "median", "within_10")


def comparison_table(tables: Mapping[str, dict], metric: str = "rotation") -> dict:
    """Methods side by side: {"metric", "methods", "groups": {group: {method: {n, mean, median,
    within_10}}}}, from each method's table (metrics_table / evaluate / sift_baseline). A method
    with `counts` (SIFT) also gets each group's `attempted` pairs: its statistics cover the
    successful ones only."""
    out = {"metric": metric, "methods": list(tables), "groups": {}}
    for g in GROUPS:
        row = {}
        for name, t in tables.items():
            if metric not in t:
                raise DatagenError(f"comparison: the {name} table has no {metric!r} rows")
            cell = {k: t[metric][g][k] for k in ("n", *STATS)}
            if "counts" in t:
                cell["attempted"] = t["counts"][g]["success"] + t["counts"][g]["failure"]
            row[name] = cell
        out["groups"][g] = row
    return out


def comparison_markdown(comp: dict) -> str:
    """The comparison as a markdown table: one row per overlap group, mean / median / <=10° per method."""
    methods = comp["methods"]
    head = ["overlap"] + [f"{m} {s}" for m in methods for s in ("n", "mean°", "median°", "≤10°")]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g in GROUPS:
        cells = [g]
        for m in methods:
            c = comp["groups"][g][m]
            n = f"{c['n']}/{c['attempted']}" if "attempted" in c else str(c["n"])
            cells += [n, _fmt(c["mean"]), _fmt(c["median"]), _fmt(c["within_10"], pct=True)]
        lines.append("| " + " | ".join(cells) + " |")
    return f"{comp['metric']} error (degrees)\n\n" + "\n".join(lines) + "\n"


def write_comparison(tables: Mapping[str, dict], path, metric: str = "rotation") -> dict:
    """The comparison as markdown at `path` and as JSON beside it (same name, .json); returns it."""
    comp = comparison_table(tables, metric)
    path = str(path)
    stem = path[:-3] if path.endswith(".md") else path
    storage.write_text(path, comparison_markdown(comp))
    storage.write_text(stem + ".json", json.dumps(comp, indent=2) + "\n")
    return comp


CURVE_COLOURS = ((200, 90, 30), (40, 140, 240), (60, 160, 60), (150, 60, 170), (0, 0, 0))  # BGR


def error_curve(angle_deg, error_deg, bin_deg: float = 15.0) -> list[tuple[float, float, int]]:
    """(bin centre, median error, n) per `bin_deg`-wide bin of the true angle (0-180), empty bins left out."""
    a, e = np.asarray(angle_deg, float), np.asarray(error_deg, float)
    edges = np.arange(0.0, 180.0 + bin_deg, bin_deg)
    k = np.clip(np.digitize(a, edges) - 1, 0, len(edges) - 2)
    return [(float(edges[i] + bin_deg / 2), float(np.median(e[k == i])), int((k == i).sum()))
            for i in range(len(edges) - 1) if (k == i).any()]


def plot_error_curves(curves: Mapping[str, dict], path, size=(800, 480), bin_deg: float = 15.0) -> str:
    """A PNG of median geodesic error against the true relative rotation angle, one line per method
    (`curves`: name -> pair_errors dict), drawn with OpenCV; the overlap class limits marked."""
    import cv2
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 60, 20, 40, 50
    pw, ph = w - left - right, h - top - bottom
    pts = {m: error_curve(c["angle_deg"], c["error_deg"], bin_deg) for m, c in curves.items()}
    peak = max([y for p in pts.values() for _, y, _ in p] + [10.0])
    ymax = min(180.0, 10.0 * np.ceil(peak / 10.0))
    xy = lambda x, y: (left + int(round(x / 180.0 * pw)), top + ph - int(round(min(y, ymax) / ymax * ph)))
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
    for x in range(0, 181, 30):
        px = xy(x, 0)[0]
        cv2.line(img, (px, top + ph), (px, top + ph + 4), (0, 0, 0), 1)
        cv2.putText(img, f"{x}", (px - 10, top + ph + 18), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for y in np.linspace(0, ymax, 5):
        py = xy(0, y)[1]
        cv2.line(img, (left - 4, py), (left, py), (0, 0, 0), 1)
        cv2.putText(img, f"{y:g}", (8, py + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for m in (geo.LARGE_MAX_DEG, geo.SMALL_MAX_DEG):
        cv2.line(img, xy(m, 0), xy(m, ymax), (180, 180, 180), 1, cv2.LINE_AA)
    cv2.putText(img, "true rotation angle (deg)", (left + pw // 2 - 90, h - 12), font, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.putText(img, "median geodesic error (deg)", (left, 18), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    x_leg = left + pw - 200
    for i, (m, p) in enumerate(pts.items()):
        col = CURVE_COLOURS[i % len(CURVE_COLOURS)]
        line = np.array([xy(x, y) for x, y, _ in p], np.int32)
        if len(line) > 1:
            cv2.polylines(img, [line], False, col, 2, cv2.LINE_AA)
        for q in line:
            cv2.circle(img, tuple(int(v) for v in q), 3, col, -1, cv2.LINE_AA)
        cv2.line(img, (x_leg, top + 14 + 18 * i), (x_leg + 20, top + 14 + 18 * i), col, 2)
        cv2.putText(img, m, (x_leg + 26, top + 18 + 18 * i), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise DatagenError(f"{path}: could not encode the plot")
    storage.write_bytes(path, buf.tobytes())
    return str(path)
