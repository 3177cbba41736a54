"""`make learn`: a CPU-sized run that learns relative yaw, and two twins that must not.

    .venv/bin/python bench/learn.py [--out learn-out] [--steps N] [--twin-steps N] [--dev] [...]

Data: the embedded sample panoramas plus procedural street and room scenes (as `datagen demo-train`),
rendered directly at 64x64 and paired (mostly large overlap). The held-out scenes are fixed by rule
before any run (`heldout_scenes`): the real panorama `interior` and the last `synth_test` synthetic
scenes of each kind. `--dev` is the tuning mode: the held-out scenes are dropped from the catalog
altogether and the `synth_test` scenes before them are the test split (a development split of
training scenes); every setting was chosen there, never on the held-out scenes.

Runs (same data, same settings, same seed; the twins may run fewer steps):
  trained   the reduced model (encoder width `width`, same correlation volume and heads);
  swapped   the same with img2 rolled by one within each training batch (images against labels);
  negated   the same with the rel_yaw label negated (a sign flip between pair stage and trainer);
and on the same test pairs the constant predictor (all angles 0) and the SIFT baseline.

Writes OUT/run (the trained run: `datagen eval OUT/run OTHER_DATA` works), OUT/twins/{swapped,negated},
OUT/data, OUT/panoramas, and OUT/learn.json: per predictor and overlap class, n and the medians
(`learn_summary`), plus the options, timings and full tables.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import os
import resource
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from datagen import geometry as geo  # noqa: E402
from datagen import storage  # noqa: E402
from datagen.training.baseline import sift_baseline  # noqa: E402
from datagen.training.demo import demo_catalog  # noqa: E402
from datagen.training.evaluate import constant_table, eval_loader, predict, table_from_logits, true_angles_for  # noqa: E402
from datagen.model import HEADS  # noqa: E402
from datagen.model.checkpoint import CHECKPOINT, load_checkpoint, model_from_checkpoint  # noqa: E402
from datagen.pairs.stage import pair_dataset  # noqa: E402
from datagen.training.train import make_loader, train  # noqa: E402
from datagen.views.render import render_dataset  # noqa: E402

LEARN = dict(steps=1500, twin_steps=400, image_size=64, width=0.125, skips=True, batch_size=16, lr=2e-3,
             views_per_pano=100, pitch=15.0, overlap_mix="large=0.8,small=0.1,none=0.1",
             synth_scenes=20, synth_test=2, synth_width=512, synth_seed=0, real_test="interior",
             test_pairs=300, seed=0,
             # the trainer's settings the figures in docs/training.md were measured with (the
             # pre-reference defaults); the reference's own are the trainer's default now
             lr_schedule="half", beta1=0.5, beta2=0.9, encoder_pass="joint")
CLASSES = ("large", "small", "none")
PREDICTORS = ("trained", "constant", "swapped", "negated")
SUMMARY_KEYS = ("n", "rotation_median", "rel_yaw_median", "pitch1_median", "pitch2_median")


def heldout_scenes(real_test: str, synth_scenes: int, synth_test: int, synth_seed: int,
                   offset: int = 0) -> list[str]:
    """The split rule, fixed before any run: `real_test` and the last `synth_test` synthetic scenes of
    each kind; offset=1 gives the `synth_test` scenes before those (the development split, no real)."""
    hi = synth_scenes - offset * synth_test
    synth = [f"synth_{kind}_{synth_seed}_{k}" for kind in ("street", "room") for k in range(hi - synth_test, hi)]
    real = [s.strip() for s in real_test.split(",") if s.strip()] if offset == 0 else []
    return sorted(real + synth)


def drop_scenes(catalog: Path, scenes: list[str]) -> None:
    """Rewrite CATALOG without the panoramas of `scenes` (dev mode: held-out scenes never seen)."""
    with open(catalog, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["scene_id"] not in scenes]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["pano_id", "path", "scene_id", "heading_deg"], lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    storage.write_text(catalog, buf.getvalue())


class Twin:
    """A training loader with one fault put in: `roll_img2` (img2 of the next pair in the batch) or
    `negate_yaw` (rel_yaw label -> -rel_yaw). Passes the loader's epoch/state/len through."""

    def __init__(self, loader, fault: str):
        if fault not in ("roll_img2", "negate_yaw"):
            raise ValueError(f"unknown fault {fault!r}")
        self.loader, self.fault = loader, fault

    def __len__(self):
        return len(self.loader)

    def __getattr__(self, name):  # set_epoch, state_dict, load_state_dict: the wrapped loader's
        return getattr(self.loader, name)

    def __iter__(self):
        for b in self.loader:
            b = dict(b)
            if self.fault == "roll_img2":
                b["img2"] = torch.roll(b["img2"], 1, 0)
            else:
                yaw = geo.bin_to_angle(b["rel_yaw_bin"].numpy())
                b["rel_yaw_bin"] = torch.as_tensor(geo.angle_to_bin(-yaw), dtype=b["rel_yaw_bin"].dtype)
            yield b


def summary_row(table: dict, cls: str) -> dict:
    """n and the medians (degrees) of one overlap class of an evaluation table."""
    def med(metric):
        return table.get(metric, {}).get(cls, {}).get("median")
    return {"n": table["rotation"][cls]["n"], "rotation_median": med("rotation"), "rel_yaw_median": med("rel_yaw"),
            "pitch1_median": med("pitch1"), "pitch2_median": med("pitch2")}


def learn_summary(tables: dict) -> dict:
    """{predictor: {class: {n, rotation_median, rel_yaw_median, pitch1_median, pitch2_median}}}."""
    return {name: {c: summary_row(t, c) for c in CLASSES} for name, t in tables.items()}


def summary_lines(summary: dict) -> list[str]:
    """The summary as a markdown table (medians in degrees; SIFT's n counts its successes)."""
    def f(v):
        return "-" if v is None else f"{v:.1f}"
    lines = ["| predictor | overlap | n | rotation | rel_yaw | pitch1 | pitch2 |", "|---|---|---|---|---|---|---|"]
    for name, rows in summary.items():
        for c, r in rows.items():
            lines.append(f"| {name} | {c} | {r['n']} | {f(r['rotation_median'])} | {f(r['rel_yaw_median'])} | "
                         f"{f(r['pitch1_median'])} | {f(r['pitch2_median'])} |")
    return lines


def model_table(run: Path, data: Path, image_size: int) -> tuple[dict, dict]:
    """The trained run's table on DATA's test split, and the constant predictor's on the same pairs."""
    model = model_from_checkpoint(run / CHECKPOINT, load_checkpoint(run / CHECKPOINT))
    p = predict(model, eval_loader(data, split="test", batch_size=50, image_size=image_size, workers=0), "cpu")
    angles = true_angles_for(data, p["pair_id"], p["bins"])
    return (table_from_logits({k: p[k] for k in HEADS}, p["rotation"], p["overlap"], true_angles=angles),
            constant_table(p["rotation"], p["overlap"], angles))


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def make_data(out: Path, o: dict, dev: bool) -> tuple[Path, list[str]]:
    panos, data = out / "panoramas", out / "data"
    catalog = demo_catalog(panos, synth_scenes=o["synth_scenes"], synth_width=o["synth_width"],
                           synth_seed=o["synth_seed"])
    rule = (o["real_test"], o["synth_scenes"], o["synth_test"], o["synth_seed"])
    test = heldout_scenes(*rule)
    if dev:
        drop_scenes(catalog, test)
        test = heldout_scenes(*rule, offset=1)
    render_dataset(catalog, data, views_per_pano=o["views_per_pano"], size=o["image_size"], seed=o["seed"],
                   pitch_min=-o["pitch"], pitch_max=o["pitch"], workers=2, overwrite=True, progress=False)
    pair_dataset(data, overlap_mix=o["overlap_mix"], test_pairs=o["test_pairs"], test_scenes=test,
                 seed=o["seed"], workers=2, overwrite=True, progress=False)
    return data, test


def run_one(data: Path, run: Path, o: dict, steps: int, fault: str | None, progress: bool) -> dict:
    opts = dict(steps=steps, image_size=o["image_size"], batch_size=o["batch_size"], lr=o["lr"],
                width=o["width"], skips=o["skips"], workers=0, seed=o["seed"], checkpoint_every=0, log_every=25,
                lr_schedule=o["lr_schedule"], beta1=o["beta1"], beta2=o["beta2"], encoder_pass=o["encoder_pass"])
    loader = None
    if fault:
        # The same loader train() builds (same seed, same order), with the fault put in.
        torch.manual_seed(o["seed"])
        loader = Twin(make_loader(data, batch_size=o["batch_size"], image_size=o["image_size"], workers=0,
                                  seed=o["seed"], shuffle_buffer=1000, rank=None, world_size=None), fault)
    t, c = time.perf_counter(), cpu_s()
    s = train(data, run, loader=loader, overwrite=True, progress=progress, **opts)
    return {**s, "wall_s": time.perf_counter() - t, "cpu_s": cpu_s() - c}


def learn(out, *, dev: bool = False, twins: bool = True, sift: bool = True, progress: bool = False, **opts) -> dict:
    o = {**LEARN, **{k: v for k, v in opts.items() if v is not None}}
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    torch.set_num_threads(2)
    t0, c0 = time.perf_counter(), cpu_s()
    data, test = make_data(out, o, dev)
    timings = {"data_s": time.perf_counter() - t0}
    runs = {"trained": run_one(data, out / "run", o, o["steps"], None, progress)}
    tables = {}
    tables["trained"], tables["constant"] = model_table(out / "run", data, o["image_size"])
    if twins:
        for name, fault in (("swapped", "roll_img2"), ("negated", "negate_yaw")):
            runs[name] = run_one(data, out / "twins" / name, o, o["twin_steps"], fault, progress)
            tables[name] = model_table(out / "twins" / name, data, o["image_size"])[0]
    if sift:
        t = time.perf_counter()
        tables["sift"] = sift_baseline(data, split="test")
        timings["sift_s"] = time.perf_counter() - t
    timings.update(total_s=time.perf_counter() - t0, total_cpu_s=cpu_s() - c0)
    summary = learn_summary(tables)
    result = {**summary, "options": {**o, "dev": dev, "test_scenes": test}, "timings": timings,
              "runs": {k: {kk: v[kk] for kk in ("steps", "parameters", "loss", "pairs_per_s", "wall_s", "cpu_s")}
                       for k, v in runs.items()},
              "sift_counts": tables.get("sift", {}).get("counts"), "load_avg": os.getloadavg(),
              "tables": tables}
    storage.write_text(out / "learn.json", json.dumps(result, indent=2) + "\n")
    return result


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="learn-out")
    ap.add_argument("--dev", action="store_true", help="tune on a development split of training scenes")
    ap.add_argument("--no-twins", action="store_true")
    ap.add_argument("--no-sift", action="store_true")
    ap.add_argument("--progress", action="store_true")
    for k, v in LEARN.items():
        if isinstance(v, bool):
            ap.add_argument(f"--{k.replace('_', '-')}", type=lambda s: s.lower() in ("1", "true", "yes"), default=None)
        else:
            ap.add_argument(f"--{k.replace('_', '-')}", type=type(v), default=None)
    a = vars(ap.parse_args(argv))
    flags = {k: a.pop(k) for k in ("out", "dev", "no_twins", "no_sift", "progress")}
    r = learn(flags["out"], dev=flags["dev"], twins=not flags["no_twins"], sift=not flags["no_sift"],
              progress=flags["progress"], **a)
    print("\n".join(summary_lines({k: r[k] for k in (*PREDICTORS, "sift") if k in r})))
    print(json.dumps({"timings": r["timings"], "runs": r["runs"], "sift_counts": r["sift_counts"],
                      "load_avg": r["load_avg"]}, indent=1))


if __name__ == "__main__":
    main()
