"""Where the model runs: the device and the autocast dtype (shared by training and evaluation)."""
from __future__ import annotations

import os

import torch


def pick_device(device: str | None = None) -> torch.device:
    """`device` when given; else this process's CUDA device (LOCAL_RANK under torchrun), else the CPU."""
    if device:
        return torch.device(device)
    if torch.cuda.is_available():
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    return torch.device("cpu")


def amp_dtype(device: torch.device) -> torch.dtype | None:
    """bf16 where the GPU has it, fp16 otherwise; None (fp32) on CPU."""
    if device.type != "cuda":
        return None
    return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
