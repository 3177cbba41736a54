"""The GPU run as one command (`bench/gpu.sh`, `make gpu`): data, 200 steps of the full model, a resume,
an evaluation, and the figures that say whether the GPU path works and how fast.

1. data: the embedded sample panoramas rendered (256 px views) and paired (the interior panorama's
   pairs held out for the test split);
2. the CPU/CUDA check: one model, the same first batch; its fp32 loss on the CPU against its loss
   under autocast on the device (bf16 where supported), relative tolerance --loss-rtol;
3. training: the full model at --image-size, --batch-size, through PairLoader(device=DEVICE), for
   --steps steps, stopped at half with a checkpoint and resumed from it once;
4. evaluation of the run on the test split; the figures as one JSON object (stdout and OUT/gpu.json):
   step time, pairs/s, peak GPU memory, the loader's share of the step time (time spent waiting in
   the loader's next() over the wall time of the steps), the loss check, the evaluation medians.

`--device cpu --steps 4 --smoke` runs every step on the CPU at tiny sizes and an eighth of the width
(`--width 0.125`; the tests' twin).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from datagen.training.evaluate import evaluate
from datagen.loader import PairLoader
from datagen.model import rotation_loss
from datagen.model.checkpoint import build_model
from datagen.model.device import amp_dtype
from datagen.pairs.stage import pair_dataset
from datagen.training.train import DEFAULTS, train
from datagen.views.render import render_dataset

TEST_SCENE = "interior"
SMOKE = dict(image_size=64, view_size=64, batch_size=4, views=12, test_pairs=20, workers=0, width=0.125)


class TimedLoader:
    """A loader whose next() waits are summed in `wait_s` (set_epoch / state / len passed through)."""

    def __init__(self, loader):
        self.loader, self.wait_s, self.batches = loader, 0.0, 0

    def __len__(self):
        return len(self.loader)

    def __getattr__(self, name):  # set_epoch, state_dict, load_state_dict: the wrapped loader's
        return getattr(self.loader, name)

    def __iter__(self):
        it = iter(self.loader)
        while True:
            t0 = time.perf_counter()
            try:
                batch = next(it)
            except StopIteration:
                return
            if batch["img1"].is_cuda:
                torch.cuda.synchronize()
            self.wait_s += time.perf_counter() - t0
            self.batches += 1
            yield batch


def make_data(out: Path, *, views: int, view_size: int, test_pairs: int, workers: int) -> Path:
    data = out / "data"
    render_dataset(None, data, views_per_pano=views, size=view_size, seed=0, workers=max(1, workers), overwrite=True,
                   progress=False, allow_small=True)
    pair_dataset(data, test_pairs=test_pairs, test_scenes=[TEST_SCENE], seed=0, workers=max(1, workers), overwrite=True,
                 progress=False)
    return data


def loader_for(data, device, *, batch_size, image_size, workers, seed=0):
    return PairLoader(data, split="train", batch_size=batch_size, image_size=image_size, shuffle=True,
                      shuffle_buffer=200, seed=seed, num_workers=workers, ragged="drop", device=device)


def loss_check(data, device: torch.device, *, batch_size: int, image_size: int, rtol: float,
               width: float = 1.0) -> dict:
    """One model's loss on the same first batch: fp32 on the CPU vs autocast (amp_dtype) on `device`."""
    batch = next(iter(loader_for(data, None, batch_size=batch_size, image_size=image_size, workers=0)))
    torch.manual_seed(0)
    model = build_model({**DEFAULTS, "image_size": image_size, "width": width}).train()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    with torch.no_grad():
        cpu_loss, _ = rotation_loss(model(batch["img1"], batch["img2"]), batch)
    model.load_state_dict(state)  # the CPU pass moved the BatchNorm running statistics
    model = model.to(device)
    dtype = amp_dtype(device)
    with torch.no_grad(), torch.autocast(device.type, dtype=dtype, enabled=dtype is not None):
        dev_loss, _ = rotation_loss(model(batch["img1"].to(device), batch["img2"].to(device)), batch)
    cpu, dev = float(cpu_loss), float(dev_loss)
    rel = abs(dev - cpu) / abs(cpu)
    return {"cpu_fp32": cpu, "device": dev, "device_dtype": str(dtype).replace("torch.", "") if dtype else "fp32",
            "rel_diff": rel, "rtol": rtol, "match": rel <= rtol}


def run(args) -> dict:
    out = Path(args.out)
    device = torch.device(args.device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise SystemExit("gpu.py: --device cuda but CUDA is not available (use --device cpu --smoke)")
        torch.cuda.reset_peak_memory_stats(device)
    t0 = time.perf_counter()
    data = make_data(out, views=args.views, view_size=args.view_size, test_pairs=args.test_pairs,
                     workers=args.workers)
    t_data = time.perf_counter() - t0
    check = loss_check(data, device, batch_size=args.batch_size, image_size=args.image_size, rtol=args.loss_rtol,
                       width=args.width)

    run_dir, half = out / "run", max(1, args.steps // 2)
    opts = dict(steps=args.steps, batch_size=args.batch_size, image_size=args.image_size, checkpoint_every=0,
                log_every=1, device=str(device), width=args.width)
    timed = []
    t1 = time.perf_counter()
    for resume in (False, True):  # stop at half with a checkpoint, then resume from it once
        loader = TimedLoader(loader_for(data, device, batch_size=args.batch_size, image_size=args.image_size,
                                        workers=args.workers))
        s = train(data, run_dir, loader=loader, resume=resume, overwrite=not resume,
                  stop_after=None if resume else half, **opts)
        timed.append(loader)
    t_train = time.perf_counter() - t1
    log = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    steps_run = sum(t.batches for t in timed)
    # the step time: wall time of the logged steps after the first of each invocation (warm-up)
    first_leg = [x for x in log if x["step"] <= half]
    second_leg = [x for x in log if x["step"] > half]
    legs = [(leg[-1]["time_s"] - leg[0]["time_s"], len(leg) - 1) for leg in (first_leg, second_leg) if len(leg) > 1]
    step_s = sum(t for t, _ in legs) / max(1, sum(n for _, n in legs)) if legs else float("nan")
    wait = sum(t.wait_s for t in timed)
    table = evaluate(run_dir, data, device=str(device), workers=args.workers, batch_size=args.batch_size)
    result = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "steps": s["steps"], "resumed_at": half, "batch_size": args.batch_size, "image_size": args.image_size,
        "width": args.width,
        "amp": s["amp"], "step_s": step_s, "pairs_per_s": args.batch_size / step_s if step_s == step_s else None,
        "loader_share": wait / max(1e-9, t_train), "loader_wait_s": wait, "train_s": t_train, "data_s": t_data,
        "steps_run": steps_run, "peak_gpu_mem_gib": (torch.cuda.max_memory_allocated(device) / 2 ** 30
                                                    if device.type == "cuda" else None),
        "first_loss": log[0]["loss"], "last_loss": log[-1]["loss"], "loss_check": check,
        "eval": {g: table["rotation"][g] for g in ("large", "small", "none", "all")},
        "total_s": time.perf_counter() - t0,
    }
    (out / "gpu.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--out", default="gpu-out")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--batch-size", type=int, default=20)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--views", type=int, default=120, help="views per sample panorama")
    p.add_argument("--view-size", type=int, default=256)
    p.add_argument("--test-pairs", type=int, default=200)
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--loss-rtol", type=float, default=2e-2)
    p.add_argument("--width", type=float, default=1.0, help="the encoder's width multiplier (1: the full model)")
    p.add_argument("--smoke", action="store_true", help="tiny sizes (SMOKE); options given still win")
    if p.parse_known_args(argv)[0].smoke:
        p.set_defaults(**SMOKE)
    return p.parse_args(argv)


def main(argv=None) -> int:
    result = run(parse(argv))
    print(json.dumps(result, indent=2))
    return 0 if result["loss_check"]["match"] else 1


if __name__ == "__main__":
    sys.exit(main())
