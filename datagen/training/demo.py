"""`datagen demo-train`: a CPU-sized training run on data generated from the embedded default.

The real sample panoramas and procedural street and room scenes are rendered and paired; the untrained
model and the constant predictor are evaluated, the model is trained briefly and evaluated again, all
on the same test pairs of held-out scenes (`demo_test_scenes`), per group (real, synthetic).
"""
from __future__ import annotations

import csv
import io
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from datagen import DatagenError, storage
from datagen.training.evaluate import constant_table, eval_loader, predict, table_from_logits, true_angles_for
from datagen.model import HEADS
from datagen.model.checkpoint import CHECKPOINT, build_model, load_checkpoint, model_from_checkpoint
from datagen.pairs.stage import pair_dataset
from datagen.runtime.seeding import check_seed
from datagen.shards.pairs import read_pairs
from datagen.sources.catalog import load_catalog
from datagen.sources.synth import synth_dataset
from datagen.training.train import DEFAULTS, train
from datagen.views.render import render_dataset

# workers=0: decoding 64-px JPEGs is cheap beside the model, and a forked loader worker can hang in
# cv2 after this process used OpenCV's thread pool to render (seen with cv2 5.1).
DEMO = dict(steps=300, image_size=64, batch_size=8, views_per_pano=100, view_size=64, overlap_mix="large=1",
            synth_scenes=20, synth_test=2, synth_width=512, synth_seed=0, real_test="interior",
            test_pairs=400, lr=5e-4, workers=0)
REAL, SYNTH = "real", "synth"
# The shipped panoramas the demo trains and tests on: the split rule and the figures in
# docs/training.md were fixed on these three (two outdoor for training, interior held out).
DEMO_PANORAMAS = ("city", "courtyard", "interior")


def demo_catalog(folder, *, synth_scenes: int, synth_width: int, synth_seed: int) -> Path:
    """One catalog: the shipped real panoramas of DEMO_PANORAMAS plus one synthetic panorama in each
    of `synth_scenes` street and `synth_scenes` room scenes. No positions: the demo pairs views of
    one panorama only."""
    folder = Path(folder)
    rows = [(p.pano_id, p.path, p.scene_id, p.heading_deg) for p in load_catalog(None).panoramas
            if p.pano_id in DEMO_PANORAMAS]
    for kind in ("street", "room"):
        sub = folder / kind
        synth_dataset(sub, kind=kind, n_panos=synth_scenes, n_scenes=synth_scenes, width=synth_width,
                      seed=synth_seed, workers=2, overwrite=True)
        with open(sub / "catalog.csv", newline="") as f:
            rows += [(r["pano_id"], str((sub / r["path"]).resolve()), r["scene_id"], float(r["heading_deg"]))
                     for r in csv.DictReader(f)]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["pano_id", "path", "scene_id", "heading_deg"])
    w.writerows(rows)
    storage.write_text(folder / "catalog.csv", buf.getvalue())
    return folder / "catalog.csv"


def demo_test_scenes(real_test: str, synth_scenes: int, synth_test: int, synth_seed: int) -> list[str]:
    """The split rule, fixed before any result: the real panorama `real_test` and the last `synth_test`
    synthetic scenes of each kind (scene ids synth_<kind>_<seed>_<k>, k counted from 0)."""
    synth = [f"synth_{kind}_{synth_seed}_{k}" for kind in ("street", "room")
             for k in range(synth_scenes - synth_test, synth_scenes)]
    return sorted([s.strip() for s in real_test.split(",") if s.strip()] + synth)


def split_tables(model: nn.Module, data, *, image_size: int, workers: int, baselines: bool = False) -> dict:
    """The evaluation tables of `model` on DATA's test pairs, one per group: "real" (the real
    panorama's pairs) and "synth" (the synthetic scenes' pairs); with the constant predictor's."""
    loader = eval_loader(data, split="test", batch_size=25, image_size=image_size, workers=workers)
    p = predict(model, loader, "cpu")
    t = read_pairs(data, columns=["pair_id", "scene1"]).to_pydict()
    scene = dict(zip(t["pair_id"], t["scene1"]))
    group = np.array([SYNTH if scene[i].startswith("synth_") else REAL for i in p["pair_id"]])
    angles = true_angles_for(data, p["pair_id"], p["bins"])
    out = {}
    for g in (REAL, SYNTH):
        m = group == g
        if not m.any():
            continue
        out[g] = {"model": table_from_logits({k: p[k][m] for k in HEADS}, p["rotation"][m], p["overlap"][m],
                                             true_angles=angles[m])}
        if baselines:
            out[g]["constant"] = constant_table(p["rotation"][m], p["overlap"][m], angles[m])
    return out


def demo_train(out, *, overwrite: bool = False, seed: int = 0, progress: bool = False, **opts) -> dict:
    """Generate data from the embedded default (the real sample panoramas + procedural street and room
    scenes), render and pair it, evaluate the untrained model and the constant predictor, train
    briefly, evaluate again, all on the same test pairs of held-out scenes (`demo_test_scenes`).

    Writes OUT/panoramas (synthetic panoramas, catalog.csv), OUT/data (views, pairs), OUT/run
    (checkpoint, metrics), OUT/demo.json (the tables per test group). Options (defaults in DEMO).
    """
    unknown = set(opts) - set(DEMO)
    if unknown:
        raise TypeError(f"unknown demo options: {sorted(unknown)}")
    o = {**DEMO, **{k: v for k, v in opts.items() if v is not None}}
    seed = check_seed(seed)
    if not 1 <= o["synth_test"] < o["synth_scenes"]:
        raise DatagenError(f"synth_test {o['synth_test']} must lie in [1, synth_scenes {o['synth_scenes']})")
    out = Path(out)
    panos, data, run = out / "panoramas", out / "data", out / "run"
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise DatagenError(f"{out}: not empty; pass --overwrite")
    t0 = time.perf_counter()
    torch.set_num_threads(DEFAULTS["threads"])
    catalog = demo_catalog(panos, synth_scenes=o["synth_scenes"], synth_width=o["synth_width"],
                           synth_seed=o["synth_seed"])
    test_scenes = demo_test_scenes(o["real_test"], o["synth_scenes"], o["synth_test"], o["synth_seed"])
    render_dataset(catalog, data, views_per_pano=o["views_per_pano"], size=o["view_size"], seed=seed,
                   workers=2, overwrite=True, progress=False)
    pair_dataset(data, overlap_mix=o["overlap_mix"], test_pairs=o["test_pairs"], test_scenes=test_scenes,
                 seed=seed, workers=2, overwrite=True, progress=False)
    t_data = time.perf_counter() - t0

    # The untrained model is the trained one's initial state (same seed, same construction).
    torch.manual_seed(seed)
    untrained = build_model({"image_size": o["image_size"], "skips": DEFAULTS["skips"]})
    before = split_tables(untrained, data, image_size=o["image_size"], workers=o["workers"], baselines=True)
    t1 = time.perf_counter()
    summary = train(data, run, overwrite=True, progress=progress, steps=o["steps"], image_size=o["image_size"],
                    batch_size=o["batch_size"], lr=o["lr"], workers=o["workers"], seed=seed,
                    checkpoint_every=0, log_every=10)
    t_train = time.perf_counter() - t1
    trained = model_from_checkpoint(run / CHECKPOINT, load_checkpoint(run / CHECKPOINT))
    after = split_tables(trained, data, image_size=o["image_size"], workers=o["workers"])
    tables = {g: {"constant": before[g]["constant"], "untrained": before[g]["model"],
                  "trained": after[g]["model"]} for g in before}
    result = {"options": {**o, "seed": seed, "test_scenes": ",".join(test_scenes)}, "data_s": t_data,
              "train_s": t_train, "total_s": time.perf_counter() - t0, "train": summary, "splits": tables}
    storage.write_text(out / "demo.json", json.dumps(result, indent=2) + "\n")
    return result


def demo_lines(result: dict) -> list[str]:
    """The headline figures per test group: median / mean error and share within 10 deg, per predictor."""
    lines = []
    for split, tables in result["splits"].items():
        for g in ("large", "small", "none", "all"):
            parts = []
            for name in ("constant", "untrained", "trained"):
                r = tables[name]["rotation"][g]
                if r["n"]:
                    parts.append(f"{name} {r['median']:.1f}/{r['mean']:.1f}/{100 * r['within_10']:.0f}%")
            if parts and g != "all":
                n = tables["trained"]["rotation"][g]["n"]
                lines.append(f"{split:>5} {g} (n={n}): median/mean/<=10deg  " + "  ".join(parts))
    return lines
