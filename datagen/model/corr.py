"""The 4D all-pairs correlation volume, computed by one matrix product (as in RAFT)."""
from __future__ import annotations

import torch


def correlation_volume(f1: torch.Tensor, f2: torch.Tensor) -> torch.Tensor:
    """Dot products of every feature of image 1 with every feature of image 2.

    f1, f2: (B, C, H, W). Returns (B, H*W, H, W): channel i = y1*W + x1 indexes a position of
    image 1, the spatial axes are image 2's positions; scaled by 1/sqrt(C) so the scale does
    not grow with the feature width.
    """
    b, c, h, w = f1.shape
    if f2.shape != f1.shape:
        raise ValueError(f"feature maps differ in shape: {tuple(f1.shape)} vs {tuple(f2.shape)}")
    corr = torch.matmul(f1.reshape(b, c, h * w).transpose(1, 2), f2.reshape(b, c, h * w))
    return corr.reshape(b, h * w, h, w) / c ** 0.5
