"""Training the reference rotation model on pair shards.

`train(data, out, ...)` streams batches from `datagen.loader.pairloader.PairLoader` (or any iterable of the
same batch dicts), optimises the sum of the three heads' cross-entropies with Adam
(betas 0.5, 0.9), lr 5e-4 held for the first half of the steps then decayed linearly to 5e-6, and
writes into the run folder:

    checkpoint.pt   model, optimiser, scheduler, grad scaler, loader state, step/epoch (atomic)
    config.json     the options and the model configuration (what `evaluate` rebuilds)
    metrics.jsonl   one JSON object per logged step (loss per head, lr, pairs/s)

On CUDA it runs under torch.autocast (bf16 where supported, else fp16 with a GradScaler); on CPU in
fp32 with 2 threads. Under torchrun with WORLD_SIZE > 1 the model is wrapped in DDP, the loader
splits by rank, and only rank 0 writes.
"""
from __future__ import annotations

import io
import json
import math
import os
import time
from pathlib import Path
from typing import Any, Iterable

import torch
from torch import nn

from datagen import DatagenError, seeding, storage
from datagen.model import HEADS, RotationModel, count_parameters, rotation_loss

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.json"
METRICS = "metrics.jsonl"

DEFAULTS: dict[str, Any] = dict(
    epochs=None, steps=None, batch_size=20, lr=5e-4, lr_min=5e-6, image_size=128, workers=2,
    seed=0, shuffle_buffer=1000, skips=False, log_every=10, checkpoint_every=500, threads=2,
)
DEFAULT_EPOCHS = 20  # the reference's SUN360 schedule


def lr_factor(step: int, total: int, lr: float, lr_min: float) -> float:
    """1 for the first half of the steps, then linear down to lr_min / lr at the last step."""
    half = total / 2.0
    if step <= half or total <= 1:
        return 1.0
    t = min(1.0, (step - half) / max(1.0, (total - 1) - half))
    return 1.0 - t * (1.0 - lr_min / lr)


def pick_device(device: str | None = None) -> torch.device:
    if device:
        return torch.device(device)
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", 0))
        return torch.device("cuda", local)
    return torch.device("cpu")


def amp_dtype(device: torch.device) -> torch.dtype | None:
    """bf16 where the GPU has it, fp16 otherwise; None (fp32) on CPU."""
    if device.type != "cuda":
        return None
    return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16


def _dist_info() -> tuple[int, int]:
    ws = int(os.environ.get("WORLD_SIZE", 1))
    rank = int(os.environ.get("RANK", 0))
    return rank, ws


def _to(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


def make_loader(data, *, batch_size: int, image_size: int, workers: int, seed: int,
                shuffle_buffer: int, rank: int | None, world_size: int | None, split: str = "train",
                shuffle: bool = True, ragged: str = "drop"):
    from datagen.loader.pairloader import PairLoader  # written alongside; imported late so the model works without it
    return PairLoader(data, split=split, batch_size=batch_size, image_size=image_size, shuffle=shuffle,
                      shuffle_buffer=shuffle_buffer, seed=seed, num_workers=workers, rank=rank,
                      world_size=world_size, ragged=ragged)


def save_checkpoint(path: str | os.PathLike, state: dict) -> None:
    """torch.save into memory, then one atomic write: a crash never leaves half a checkpoint."""
    buf = io.BytesIO()
    torch.save(state, buf)
    storage.write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    if not storage.exists(path):
        raise DatagenError(f"{path}: no checkpoint")
    try:
        return torch.load(io.BytesIO(storage.read_bytes(path)), map_location=map_location, weights_only=False)
    except Exception as e:  # torch raises several types for a damaged file
        raise DatagenError(f"{path}: unreadable checkpoint: {e}") from e


def build_model(config: dict) -> RotationModel:
    return RotationModel(image_size=config["image_size"], feat_channels=config.get("feat_channels", 32),
                         skips=config.get("skips", False), zdim=config.get("zdim", 512))


def _trim_metrics(path: Path, step: int) -> None:
    """On resume, drop log lines written after the checkpoint (they will be written again)."""
    if not path.exists():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln).get("step", 0) <= step]
    storage.write_text(path, "".join(ln + "\n" for ln in keep))


class _Progress:
    """A rich progress bar with loss and throughput; a no-op when disabled."""

    def __init__(self, enabled: bool, total: int, start: int):
        self.bar = None
        if not enabled:
            return
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                   TimeElapsedColumn, TimeRemainingColumn)
        self.bar = Progress(TextColumn("train"), BarColumn(), MofNCompleteColumn(),
                            TextColumn("loss {task.fields[loss]}"), TextColumn("{task.fields[rate]} pairs/s"),
                            TimeElapsedColumn(), TimeRemainingColumn(), transient=False)
        self.task = self.bar.add_task("train", total=total, completed=start, loss="-", rate="-")
        self.bar.start()

    def update(self, step: int, loss: float, rate: float) -> None:
        if self.bar is not None:
            self.bar.update(self.task, completed=step, loss=f"{loss:.3f}", rate=f"{rate:.1f}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def train(data, out, *, loader: Iterable | None = None, resume: bool = False, overwrite: bool = False,
          device: str | None = None, progress: bool = False, stop_after: int | None = None,
          **opts) -> dict:
    """Train the model on DATA's train split into the run folder OUT; returns a summary dict.

    opts (defaults in DEFAULTS): epochs or steps (steps wins; neither: 20 epochs), batch_size, lr,
    lr_min, image_size, workers, seed, shuffle_buffer, skips, log_every, checkpoint_every, threads.
    `loader` replaces the PairLoader (any iterable of batch dicts; set_epoch / state_dict /
    load_state_dict / len are used when present). Checkpoints: every `checkpoint_every` steps and at
    each epoch's end (0: only when this invocation ends). `stop_after` ends this invocation after that many
    steps with a checkpoint (a pre-emptible job; `resume=True` continues exactly).
    """
    unknown = set(opts) - set(DEFAULTS)
    if unknown:
        raise TypeError(f"unknown train options: {sorted(unknown)}")
    cfg = {**DEFAULTS, **{k: v for k, v in opts.items() if v is not None}}
    seeding.check_seed(cfg["seed"])
    out = Path(out)
    ckpt_path, metrics_path = out / CHECKPOINT, out / METRICS

    rank, world = _dist_info()
    distributed = world > 1
    dev = pick_device(device)
    own_group = distributed and not torch.distributed.is_initialized()
    if own_group:
        torch.distributed.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    elif cfg["threads"]:
        torch.set_num_threads(int(cfg["threads"]))
    is_main = rank == 0

    state = None
    if resume:
        state = load_checkpoint(ckpt_path)
        cfg = {**state["config"], **{k: v for k, v in opts.items() if v is not None}}
        # Architecture and data shape cannot change under a checkpoint.
        for k in ("image_size", "skips"):
            if cfg[k] != state["config"][k]:
                raise DatagenError(f"{ckpt_path}: trained with {k}={state['config'][k]}, asked for {cfg[k]}")
    elif ckpt_path.exists() and not overwrite:
        raise DatagenError(f"{out}: holds a run already (checkpoint.pt); pass --resume or --overwrite")

    if cfg["image_size"] % 64:
        raise DatagenError(f"image size {cfg['image_size']} must be a multiple of 64")

    torch.manual_seed(cfg["seed"])
    if loader is None:
        loader = make_loader(data, batch_size=cfg["batch_size"], image_size=cfg["image_size"],
                             workers=cfg["workers"], seed=cfg["seed"], shuffle_buffer=cfg["shuffle_buffer"],
                             rank=rank if distributed else None, world_size=world if distributed else None)
    per_epoch = len(loader) if hasattr(loader, "__len__") else None
    if cfg["steps"]:
        total = int(cfg["steps"])
    else:
        if not per_epoch:
            raise DatagenError(f"{data}: no training batches (empty train split?)")
        total = int(cfg["epochs"] or DEFAULT_EPOCHS) * per_epoch
    cfg["total_steps"] = total

    model = build_model(cfg).to(dev)
    n_params = count_parameters(model)
    optim = torch.optim.Adam(model.parameters(), lr=cfg["lr"], betas=(0.5, 0.9))
    sched = torch.optim.lr_scheduler.LambdaLR(
        optim, lambda s: lr_factor(s, total, cfg["lr"], cfg["lr_min"]))
    dtype = amp_dtype(dev)
    scaler = torch.amp.GradScaler("cuda", enabled=dtype == torch.float16)

    step, epoch = 0, 0
    if state is not None:
        model.load_state_dict(state["model"])
        optim.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        scaler.load_state_dict(state["scaler"])
        step, epoch = state["step"], state["epoch"]
        torch.set_rng_state(state["rng"])
        if state.get("loader") is not None and hasattr(loader, "load_state_dict"):
            loader_state = state["loader"]
            saved_world = len(loader_state) if isinstance(loader_state, list) else 1
            if saved_world != world:  # each rank's place in the epoch depends on the world size
                raise DatagenError(f"{ckpt_path}: saved by {saved_world} process(es), resumed with {world}; "
                                   f"resume with the same number of processes")
            if distributed:
                loader_state = loader_state[rank]
            if hasattr(loader, "set_epoch"):
                loader.set_epoch(epoch)
            loader.load_state_dict(loader_state)

    net: nn.Module = model
    if distributed:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)

    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        storage.write_text(out / CONFIG, json.dumps({**cfg, "parameters": n_params, "world_size": world}, indent=2))
        if state is not None:
            _trim_metrics(metrics_path, step)
        elif metrics_path.exists():
            metrics_path.unlink()

    def checkpoint() -> None:
        loader_state = loader.state_dict() if hasattr(loader, "state_dict") else None
        if distributed:  # every rank's loader position, gathered to rank 0
            gathered = [None] * world
            torch.distributed.all_gather_object(gathered, loader_state)
            loader_state = gathered
        if is_main:
            save_checkpoint(ckpt_path, {
                "model": model.state_dict(), "optimizer": optim.state_dict(), "scheduler": sched.state_dict(),
                "scaler": scaler.state_dict(), "step": step, "epoch": epoch, "loader": loader_state,
                "rng": torch.get_rng_state(), "config": cfg})

    bar = _Progress(progress and is_main, total, step)
    first_step, t0, seen, last_loss = step, time.perf_counter(), 0, math.nan
    log = open(metrics_path, "a") if is_main else None
    if state is None and hasattr(loader, "set_epoch"):
        loader.set_epoch(epoch)
    resumed = state is not None  # a resumed loader may sit at the very end of its epoch
    try:
        done = step >= total
        while not done:
            got_batch = False
            for batch in loader:
                got_batch = True
                net.train()
                batch = _to(batch, dev)
                with torch.autocast(dev.type, dtype=dtype, enabled=dtype is not None):
                    logits = net(batch["img1"], batch["img2"])
                loss, parts = rotation_loss(logits, batch)
                optim.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                scaler.step(optim)
                scaler.update()
                sched.step()
                step += 1
                seen += batch["img1"].shape[0] * world
                last_loss = loss.item()
                rate = seen / max(1e-9, time.perf_counter() - t0)
                bar.update(step, last_loss, rate)
                if is_main and (step % cfg["log_every"] == 0 or step == total):
                    log.write(json.dumps({"step": step, "epoch": epoch, "loss": last_loss, **parts,
                                          "lr": optim.param_groups[0]["lr"], "pairs_per_s": rate,
                                          "time_s": time.perf_counter() - t0}) + "\n")
                    log.flush()
                if step >= total or (stop_after and step - first_step >= stop_after):
                    done = True
                    break
                if cfg["checkpoint_every"] and step % cfg["checkpoint_every"] == 0:
                    checkpoint()
            else:
                if not got_batch and not resumed:
                    raise DatagenError(f"{data}: the loader yielded no batches")
                # The epoch is complete: the saved loader state is the start of the next one.
                epoch += 1
                if hasattr(loader, "set_epoch"):
                    loader.set_epoch(epoch)
                if cfg["checkpoint_every"]:
                    checkpoint()
            resumed = False
        checkpoint()
    finally:
        bar.close()
        if log is not None:
            log.close()
    stopped_early = step < total
    if distributed and own_group:
        torch.distributed.destroy_process_group()
    return {"run": str(out), "steps": step, "total_steps": total, "epoch": epoch, "loss": last_loss,
            "parameters": n_params, "device": str(dev), "amp": str(dtype).replace("torch.", "") if dtype else "fp32",
            "pairs_per_s": seen / max(1e-9, time.perf_counter() - t0), "stopped_early": stopped_early,
            "heads": list(HEADS)}


# --- demo-train: a CPU-sized run on data generated from the embedded default ---

# workers=0: decoding 64-px JPEGs is cheap beside the model, and a forked loader worker can hang in
# cv2 after this process used OpenCV's thread pool to render (seen with cv2 5.1).
DEMO = dict(steps=300, image_size=64, batch_size=8, views_per_pano=100, view_size=64, overlap_mix="large=1",
            synth_scenes=20, synth_test=2, synth_width=512, synth_seed=0, real_test="interior",
            test_pairs=400, lr=5e-4, workers=0)
REAL, SYNTH = "real", "synth"


def demo_catalog(folder, *, synth_scenes: int, synth_width: int, synth_seed: int) -> Path:
    """The embedded default's panoramas in one catalog: the shipped real panoramas plus one synthetic
    panorama in each of `synth_scenes` street and `synth_scenes` room scenes. No positions: the demo
    pairs views of one panorama only."""
    import csv
    from datagen.sources.catalog import load_catalog
    from datagen.sources.synth import synth_dataset
    folder = Path(folder)
    rows = [(p.pano_id, p.path, p.scene_id, p.heading_deg) for p in load_catalog(None).panoramas]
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
    import numpy as np
    import pyarrow.parquet as pq
    from datagen.evaluate import constant_table, predict, table_from_logits, true_angles_for
    loader = make_loader(data, batch_size=25, image_size=image_size, workers=workers, seed=0, shuffle_buffer=1,
                         rank=0, world_size=1, split="test", shuffle=False, ragged="pad")
    p = predict(model, loader, "cpu")
    t = pq.read_table(Path(data) / "pairs.parquet", columns=["pair_id", "scene1"]).to_pydict()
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
    from datagen.pairs.stage import pair_dataset
    from datagen.views.render import render_dataset

    unknown = set(opts) - set(DEMO)
    if unknown:
        raise TypeError(f"unknown demo options: {sorted(unknown)}")
    o = {**DEMO, **{k: v for k, v in opts.items() if v is not None}}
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
    state = load_checkpoint(run / CHECKPOINT)
    trained = build_model(state["config"])
    trained.load_state_dict(state["model"])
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
