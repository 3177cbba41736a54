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
from datagen.shards.manifest import read_table

GROUPS = ("large", "small", "none", "all")
WITHIN_DEG = 10.0
METRICS = ("rotation", "rotation_top2", "rel_yaw", "pitch1", "pitch2")
EVAL_JSON = "eval.json"
TRUE_ANGLE_COLUMNS = ("rel_yaw_deg", "pitch1_deg", "pitch2_deg")


def overlap_codes(overlap) -> np.ndarray:
    """Overlap as 0 (large), 1 (small), 2 (none) from codes or class names."""
    a = np.asarray(overlap)
    if a.dtype.kind in "USO":
        names = {n: i for i, n in enumerate(geo.OVERLAP_CLASSES)}
        try:
            return np.array([names[str(x)] for x in a.ravel()], np.int64).reshape(a.shape)
        except KeyError as e:
            raise DatagenError(f"unknown overlap class {e.args[0]!r}; expected one of {geo.OVERLAP_CLASSES}")
    return a.astype(np.int64)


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
        t = read_table(path, kind="pairs", columns=["pair_id", *TRUE_ANGLE_COLUMNS],
                       required=["pair_id", *TRUE_ANGLE_COLUMNS]).to_pydict()
        index = {p: i for i, p in enumerate(t["pair_id"])}
        if all(p in index for p in pair_ids):
            rows = [index[p] for p in pair_ids]
            return np.stack([np.asarray(t[c], float)[rows] for c in TRUE_ANGLE_COLUMNS], -1)
    return geo.bin_to_angle(bins)


def evaluate_model(model: torch.nn.Module, data, *, loader=None, split: str = "test", batch_size: int = 50,
                   image_size: int = 128, workers: int = 2, device: str | None = None,
                   baselines: bool = False) -> dict:
    """The table of an in-memory model on DATA's split (optionally with the constant predictor's)."""
    dev = pick_device(device)
    if loader is None:
        loader = eval_loader(data, split=split, batch_size=batch_size, image_size=image_size, workers=workers)
    p = predict(model.to(dev), loader, dev)
    angles = true_angles_for(data, p["pair_id"], p["bins"])
    table = table_from_logits({k: p[k] for k in HEADS}, p["rotation"], p["overlap"], true_angles=angles)
    if baselines:
        table["constant"] = constant_table(p["rotation"], p["overlap"], angles)
    return table


def evaluate(run, data, *, split: str = "test", batch_size: int = 50, workers: int = 2,
             device: str | None = None, json_path=None, loader=None) -> dict:
    """`datagen eval RUN DATA`: the trained model of RUN on DATA's test split; writes RUN/eval.json
    (or json_path) and returns the table."""
    path = Path(run) / CHECKPOINT
    state = load_checkpoint(path)
    model = model_from_checkpoint(path, state)
    if device is None and not torch.cuda.is_available():
        torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    table = evaluate_model(model, data, loader=loader, split=split, batch_size=batch_size,
                           image_size=state["config"]["image_size"], workers=workers, device=device)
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
