"""Training the reference rotation model on pair shards.

`train(data, out, ...)` streams batches from `datagen.loader.PairLoader` (or any iterable of the
same batch dicts), optimises the sum of the three heads' cross-entropies with Adam (betas 0.9,
0.999, no weight decay) and the reference's epoch-wise 'linear' schedule (`reference_lr_factor`),
and writes into the run folder:

    checkpoint.pt   model, optimiser, scheduler, grad scaler, loader state, step/epoch (atomic)
    config.json     the options and the model configuration (what `evaluate` rebuilds)
    metrics.jsonl   one JSON object per logged step (loss per head, lr, pairs/s)

On CUDA it runs under torch.autocast (bf16 where supported, else fp16 with a GradScaler); on CPU in
fp32 with 2 threads. Under torchrun with WORLD_SIZE > 1 the model is wrapped in DDP, the loader
splits by rank, and only rank 0 writes.
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import torch
from torch import nn

from datagen import DatagenError, storage
from datagen.model import HEADS, count_parameters, rotation_loss
from datagen.model.checkpoint import (CHECKPOINT, CONFIG, MODEL_KEYS, build_model, check_resume_state, load_checkpoint,
                                      save_checkpoint)
from datagen.model.device import amp_dtype, pick_device
from datagen.training.recipes import preset_options
from datagen.runtime.progress import Bar
from datagen.runtime.seeding import check_seed

METRICS = "metrics.jsonl"
RESUME_KEYS = (*MODEL_KEYS, "optimizer", "scheduler", "scaler", "epoch", "rng")

DEFAULTS: dict[str, Any] = dict(
    epochs=None, steps=None, batch_size=20, lr=5e-4, lr_min=5e-6, image_size=128, workers=2,
    seed=0, shuffle_buffer=1000, skips=False, width=1.0, log_every=10, checkpoint_every=500, threads=2,
    beta1=0.9, beta2=0.999, weight_decay=0.0, lr_schedule="reference", step_epoch=10,
    encoder_pass="separate", feat_channels=32, zdim=512,
)
DEFAULT_EPOCHS = 20  # the reference's schedule (all its configurations)
LR_SCHEDULES = ("reference", "half")
# What a run saved before these options existed trained with: its resume keeps them.
LEGACY = dict(beta1=0.5, beta2=0.9, weight_decay=0.0, lr_schedule="half", step_epoch=10, encoder_pass="joint")
# Architecture and data shape: fixed for a run once it has a checkpoint.
FIXED_ON_RESUME = ("image_size", "skips", "width", "feat_channels", "zdim")


def reference_lr_factor(step: int, total: int, lr: float, lr_min: float, epochs: int, step_epoch: int) -> float:
    """The reference's 'linear' schedule (trainers/utils/loss_utils.py get_opt) at optimiser step `step`
    (0-based) of `total`, laid out on `epochs` epochs of total / epochs steps each.

    lambda(e) = 1 - min(1, max(0, e - step_epoch / 2) / (0.45 step_epoch)) * (1 - lr_min / lr); the
    reference steps its scheduler at the end of epoch e with `step(epoch=e)`, so epoch e >= 1 trains
    at lambda(e - 1) and epoch 0 at lambda(0). With 20 epochs and step_epoch 10: 5e-4 for epochs
    0-6, then 78 %, 56 %, 34 %, 12 %, and 1 % (5e-6) from epoch 11 on."""
    epoch = step * epochs // max(1, total)
    e = max(0, epoch - 1)
    t = min(1.0, max(0.0, e - 0.5 * step_epoch) / (0.45 * step_epoch))
    return 1.0 - t * (1.0 - lr_min / lr)


def lr_factor(step: int, total: int, lr: float, lr_min: float) -> float:
    """The 'half' schedule: 1 for the first half of the steps, then linear down to lr_min / lr at the
    last step (datagen's default before it followed the reference)."""
    half = total / 2.0
    if step <= half or total <= 1:
        return 1.0
    t = min(1.0, (step - half) / max(1.0, (total - 1) - half))
    return 1.0 - t * (1.0 - lr_min / lr)


def _dist_info() -> tuple[int, int]:
    ws = int(os.environ.get("WORLD_SIZE", 1))
    rank = int(os.environ.get("RANK", 0))
    return rank, ws


def _to(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


def make_loader(data, *, batch_size: int, image_size: int, workers: int, seed: int, shuffle_buffer: int,
                rank: int | None, world_size: int | None):
    """The shuffled PairLoader over DATA's train split (this rank's part of it under torchrun)."""
    from datagen.loader import PairLoader  # late: the model and its tests work without the loader's imports
    return PairLoader(data, split="train", batch_size=batch_size, image_size=image_size, shuffle=True,
                      shuffle_buffer=shuffle_buffer, seed=seed, num_workers=workers, rank=rank,
                      world_size=world_size, ragged="drop")


def _trim_metrics(path: Path, step: int) -> None:
    """On resume, drop log lines written after the checkpoint (they will be written again)."""
    if not path.exists():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln).get("step", 0) <= step]
    storage.write_text(path, "".join(ln + "\n" for ln in keep))


@dataclass
class Run:
    """One invocation's training state: the options, where it runs, the model and its optimiser."""
    data: Any
    out: Path
    cfg: dict
    rank: int
    world: int
    dev: torch.device
    dtype: torch.dtype | None
    loader: Any
    total: int
    model: nn.Module
    net: nn.Module
    optim: torch.optim.Optimizer
    sched: Any
    scaler: torch.amp.GradScaler
    n_params: int
    step: int = 0
    epoch: int = 0
    resumed: bool = False

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def checkpoint_path(self) -> Path:
        return self.out / CHECKPOINT

    @property
    def metrics_path(self) -> Path:
        return self.out / METRICS


def _options(out: Path, opts: dict, resume: bool, overwrite: bool,
             preset: str | None = None) -> tuple[dict, dict | None]:
    """The run's options (a resumed run's own, overridden by those given; a new run's from DEFAULTS,
    then the preset, then those given) and the checkpoint to resume."""
    unknown = set(opts) - set(DEFAULTS)
    if unknown:
        raise TypeError(f"unknown train options: {sorted(unknown)}")
    given = {k: v for k, v in opts.items() if v is not None}
    ckpt_path = out / CHECKPOINT
    state = None
    if resume:
        state = load_checkpoint(ckpt_path, keys=RESUME_KEYS)
        check_resume_state(ckpt_path, state, DEFAULTS)
        if preset:
            raise DatagenError(f"{out}: --preset sets up a new run; a resumed run keeps its own options")
        # An option added since the run was saved takes the value the run trained with (LEGACY),
        # or its default.
        cfg = {**DEFAULTS, **LEGACY, **state["config"], **given}
        for k in FIXED_ON_RESUME:
            if k in state["config"] and cfg[k] != state["config"][k]:
                raise DatagenError(f"{ckpt_path}: trained with {k}={state['config'][k]}, asked for {cfg[k]}")
    else:
        if ckpt_path.exists() and not overwrite:
            raise DatagenError(f"{out}: holds a run already (checkpoint.pt); pass --resume or --overwrite")
        cfg = {**DEFAULTS, **preset_options(preset), **given}
        if preset:
            cfg["preset"] = preset
    if isinstance(cfg["width"], bool) or not (isinstance(cfg["width"], (int, float)) and 0 < cfg["width"] <= 1):
        raise DatagenError(f"width {cfg['width']!r} must lie in (0, 1] (1 is the reference model)")
    if cfg["image_size"] % 64:
        raise DatagenError(f"image size {cfg['image_size']} must be a multiple of 64")
    if cfg["lr_schedule"] not in LR_SCHEDULES:
        raise DatagenError(f"lr_schedule {cfg['lr_schedule']!r}: expected one of {', '.join(LR_SCHEDULES)}")
    cfg["seed"] = check_seed(cfg["seed"])
    return cfg, state


def schedule(cfg: dict, total: int):
    """The LambdaLR factor of the run's lr_schedule, per optimiser step."""
    lr, lr_min = cfg["lr"], cfg["lr_min"]
    if cfg["lr_schedule"] == "half":
        return lambda s: lr_factor(s, total, lr, lr_min)
    epochs, step_epoch = int(cfg["epochs"] or DEFAULT_EPOCHS), int(cfg["step_epoch"])
    return lambda s: reference_lr_factor(s, total, lr, lr_min, epochs, step_epoch)


def _total_steps(cfg: dict, loader, data) -> int:
    per_epoch = len(loader) if hasattr(loader, "__len__") else None
    if cfg["steps"]:
        return int(cfg["steps"])
    if not per_epoch:
        raise DatagenError(f"{data}: no training batches (empty train split?)")
    return int(cfg["epochs"] or DEFAULT_EPOCHS) * per_epoch


def _restore(run: Run, state: dict) -> None:
    """Put model, optimiser, RNG and loader back where the checkpoint left them."""
    try:
        run.model.load_state_dict(state["model"])
        run.optim.load_state_dict(state["optimizer"])
        run.sched.load_state_dict(state["scheduler"])
        run.scaler.load_state_dict(state["scaler"])
        torch.set_rng_state(state["rng"])
    except (RuntimeError, ValueError, TypeError, KeyError, AttributeError) as e:
        first = next((ln.strip() for ln in str(e).splitlines() if ln.strip()), type(e).__name__)
        raise DatagenError(f"{run.checkpoint_path}: does not fit this run ({first})") from None
    run.step, run.epoch, run.resumed = state["step"], state["epoch"], True
    loader = run.loader
    if state.get("loader") is not None and hasattr(loader, "load_state_dict"):
        loader_state = state["loader"]
        saved_world = len(loader_state) if isinstance(loader_state, list) else 1
        if saved_world != run.world:  # each rank's place in the epoch depends on the world size
            raise DatagenError(f"{run.checkpoint_path}: saved by {saved_world} process(es), resumed with "
                               f"{run.world}; resume with the same number of processes")
        if run.distributed:
            loader_state = loader_state[run.rank]
        if hasattr(loader, "set_epoch"):
            loader.set_epoch(run.epoch)
        loader.load_state_dict(loader_state)


def _set_up(data, out: Path, loader, cfg: dict, state: dict | None, device: str | None) -> tuple[Run, bool]:
    """The Run (restored from `state` when resuming) and whether we started the process group."""
    rank, world = _dist_info()
    dev = pick_device(device)
    own_group = world > 1 and not torch.distributed.is_initialized()
    if own_group:
        torch.distributed.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
        torch.backends.cudnn.benchmark = True  # as the reference's train.py
    elif cfg["threads"]:
        torch.set_num_threads(int(cfg["threads"]))

    # The order matters for bit-exact runs: seed, loader, then the model's initialisation draws.
    torch.manual_seed(cfg["seed"])
    if loader is None:
        loader = make_loader(data, batch_size=cfg["batch_size"], image_size=cfg["image_size"],
                             workers=cfg["workers"], seed=cfg["seed"], shuffle_buffer=cfg["shuffle_buffer"],
                             rank=rank if world > 1 else None, world_size=world if world > 1 else None)
    total = _total_steps(cfg, loader, data)
    cfg["total_steps"] = total

    model = build_model(cfg).to(dev)
    # One Adam over encoder and heads: the reference's two (opt_enc, opt_dn) share every setting,
    # and Adam's update is per parameter, so the steps are the same.
    optim = torch.optim.Adam(model.parameters(), lr=cfg["lr"], betas=(cfg["beta1"], cfg["beta2"]),
                             weight_decay=cfg["weight_decay"])
    sched = torch.optim.lr_scheduler.LambdaLR(optim, schedule(cfg, total))
    dtype = amp_dtype(dev)
    scaler = torch.amp.GradScaler("cuda", enabled=dtype == torch.float16)
    run = Run(data=data, out=out, cfg=cfg, rank=rank, world=world, dev=dev, dtype=dtype, loader=loader,
              total=total, model=model, net=model, optim=optim, sched=sched, scaler=scaler,
              n_params=count_parameters(model))
    if state is not None:
        _restore(run, state)
    if run.distributed:
        run.net = nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    return run, own_group


def _start_files(run: Run) -> None:
    """config.json, and metrics.jsonl cut back to the checkpoint (resume) or removed (a new run)."""
    if not run.is_main:
        return
    run.out.mkdir(parents=True, exist_ok=True)
    storage.write_text(run.out / CONFIG, json.dumps({**run.cfg, "parameters": run.n_params,
                                                     "world_size": run.world}, indent=2))
    if run.resumed:
        _trim_metrics(run.metrics_path, run.step)
    elif run.metrics_path.exists():
        run.metrics_path.unlink()


def _checkpoint(run: Run) -> None:
    loader = run.loader
    loader_state = loader.state_dict() if hasattr(loader, "state_dict") else None
    if run.distributed:  # every rank's loader position, gathered to rank 0
        gathered = [None] * run.world
        torch.distributed.all_gather_object(gathered, loader_state)
        loader_state = gathered
    if run.is_main:
        save_checkpoint(run.checkpoint_path, {
            "model": run.model.state_dict(), "optimizer": run.optim.state_dict(),
            "scheduler": run.sched.state_dict(), "scaler": run.scaler.state_dict(), "step": run.step,
            "epoch": run.epoch, "loader": loader_state, "rng": torch.get_rng_state(), "config": run.cfg})


def _train_step(run: Run, batch: dict) -> tuple[float, dict[str, float]]:
    """One optimiser step on one batch; the loss and its per-head parts."""
    run.net.train()
    batch = _to(batch, run.dev)
    with torch.autocast(run.dev.type, dtype=run.dtype, enabled=run.dtype is not None):
        logits = run.net(batch["img1"], batch["img2"])
    loss, parts = rotation_loss(logits, batch)
    run.optim.zero_grad(set_to_none=True)
    run.scaler.scale(loss).backward()
    run.scaler.step(run.optim)
    run.scaler.update()
    run.sched.step()
    run.step += 1
    return loss.item(), parts


def _log_line(run: Run, loss: float, parts: dict, rate: float, elapsed: float) -> str:
    return json.dumps({"step": run.step, "epoch": run.epoch, "loss": loss, **parts,
                       "lr": run.optim.param_groups[0]["lr"], "pairs_per_s": rate, "time_s": elapsed}) + "\n"


def _loop(run: Run, stop_after: int | None, bar: Bar, log) -> tuple[int, float, float]:
    """Train to the total step count (or `stop_after` steps); (pairs seen, last loss, start time)."""
    cfg, loader = run.cfg, run.loader
    first_step, t0, seen, last_loss = run.step, time.perf_counter(), 0, math.nan
    if not run.resumed and hasattr(loader, "set_epoch"):
        loader.set_epoch(run.epoch)
    resumed = run.resumed  # a resumed loader may sit at the very end of its epoch
    done = run.step >= run.total
    while not done:
        got_batch = False
        for batch in loader:
            got_batch = True
            last_loss, parts = _train_step(run, batch)
            seen += batch["img1"].shape[0] * run.world
            rate = seen / max(1e-9, time.perf_counter() - t0)
            bar.update(run.step, loss=f"{last_loss:.3f}", rate=f"{rate:.1f} pairs/s")
            if log is not None and (run.step % cfg["log_every"] == 0 or run.step == run.total):
                log.write(_log_line(run, last_loss, parts, rate, time.perf_counter() - t0))
                log.flush()
            if run.step >= run.total or (stop_after and run.step - first_step >= stop_after):
                done = True
                break
            if cfg["checkpoint_every"] and run.step % cfg["checkpoint_every"] == 0:
                _checkpoint(run)
        else:
            if not got_batch and not resumed:
                raise DatagenError(f"{run.data}: the loader yielded no batches")
            # The epoch is complete: the saved loader state is the start of the next one.
            run.epoch += 1
            if hasattr(loader, "set_epoch"):
                loader.set_epoch(run.epoch)
            if cfg["checkpoint_every"]:
                _checkpoint(run)
        resumed = False
    _checkpoint(run)
    return seen, last_loss, t0


def train(data, out, *, loader: Iterable | None = None, resume: bool = False, overwrite: bool = False,
          device: str | None = None, progress: bool = False, stop_after: int | None = None,
          preset: str | None = None, **opts) -> dict:
    """Train the model on DATA's train split into the run folder OUT; returns a summary dict.

    opts (defaults in DEFAULTS): epochs or steps (steps wins; neither: 20 epochs), batch_size, lr,
    lr_min, beta1, beta2, weight_decay, lr_schedule ("reference": the reference's epoch-wise linear
    decay laid out on `epochs` (default 20) with step_epoch; "half": held for half the steps, then
    linear to lr_min), image_size, encoder_pass, feat_channels, zdim, workers, seed, shuffle_buffer,
    skips, width (the encoder's width multiplier, 1 = the reference), log_every, checkpoint_every, threads. `preset` (a key of datagen.training.recipes.PRESETS)
    sets a reference configuration's options first; those given override it.
    `loader` replaces the PairLoader (any iterable of batch dicts; set_epoch / state_dict /
    load_state_dict / len are used when present). Checkpoints: every `checkpoint_every` steps and at
    each epoch's end (0: only when this invocation ends). `stop_after` ends this invocation after that many
    steps with a checkpoint (a pre-emptible job; `resume=True` continues exactly).
    """
    out = Path(out)
    cfg, state = _options(out, opts, resume, overwrite, preset)
    run, own_group = _set_up(data, out, loader, cfg, state, device)
    _start_files(run)
    log = open(run.metrics_path, "a") if run.is_main else None
    try:
        with Bar("train", run.total, enabled=progress and run.is_main, completed=run.step,
                 fields=("loss", "rate")) as bar:
            seen, last_loss, t0 = _loop(run, stop_after, bar, log)
    finally:
        if log is not None:
            log.close()
    if own_group:
        torch.distributed.destroy_process_group()
    dtype = run.dtype
    return {"run": str(out), "steps": run.step, "total_steps": run.total, "epoch": run.epoch, "loss": last_loss,
            "parameters": run.n_params, "device": str(run.dev),
            "amp": str(dtype).replace("torch.", "") if dtype else "fp32",
            "pairs_per_s": seen / max(1e-9, time.perf_counter() - t0), "stopped_early": run.step < run.total,
            "heads": list(HEADS)}
