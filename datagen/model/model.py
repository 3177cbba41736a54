"""The reference relative-rotation model: Siamese ResUNet -> 4D correlation volume -> three heads.

Each head classifies one angle into 360 one-degree bins (geometry.angle_to_bin): relative yaw,
pitch of view 1, pitch of view 2. The heads share no weights.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from datagen.geometry import NUM_BINS
from datagen.model.corr import correlation_volume
from datagen.model.extractor import PreActBottleneck, ResUNetEncoder, make_stage

HEADS = ("rel_yaw", "pitch1", "pitch2")
ENCODER_PASSES = ("separate", "joint")


class AngleHead(nn.Module):
    """Correlation volume (B, h*w, h, w) -> 360 logits.

    Two pre-activation bottleneck blocks (stride 2, each followed by 2x2 average pooling),
    then two fully connected layers (zdim hidden units).
    """

    def __init__(self, feat_hw: int, zdim: int = 512, bins: int = NUM_BINS):
        super().__init__()
        if feat_hw % 16:
            raise ValueError(f"feature map side {feat_hw} must be a multiple of 16 (image side of 64)")
        self.block1 = make_stage(feat_hw * feat_hw, 128, 1, 2)
        self.block2 = make_stage(128 * PreActBottleneck.expansion, 64, 1, 2)
        side = feat_hw // 16
        self.fc1 = nn.Linear(64 * PreActBottleneck.expansion * side * side, zdim)
        self.fc2 = nn.Linear(zdim, bins)

    def forward(self, corr: torch.Tensor) -> torch.Tensor:
        x = F.avg_pool2d(self.block1(corr), 2)
        x = F.avg_pool2d(self.block2(x), 2)
        return self.fc2(self.fc1(x.flatten(1)))


class RotationModel(nn.Module):
    """forward(img1, img2) -> {"rel_yaw": (B, 360), "pitch1": (B, 360), "pitch2": (B, 360)}.

    image_size must be a multiple of 64 (the heads pool the H/4 map by 16).
    encoder_pass: "separate" (the reference: the encoder runs on img1, then on img2, so in training
    each image set is normalised by its own BatchNorm batch statistics and the running statistics
    are updated twice per step) or "joint" (one pass over both, concatenated: statistics shared by
    the 2B images, one running-statistics update, one larger kernel launch). In eval mode both give
    the same result.
    """

    def __init__(self, image_size: int = 128, feat_channels: int = 32, skips: bool = False,
                 zdim: int = 512, encoder_pass: str = "separate", width: float = 1.0):
        super().__init__()
        if image_size % 64:
            raise ValueError(f"image_size {image_size} must be a multiple of 64")
        if encoder_pass not in ENCODER_PASSES:
            raise ValueError(f"encoder_pass {encoder_pass!r}: expected one of {', '.join(ENCODER_PASSES)}")
        self.encoder_pass = encoder_pass
        self.config = {"image_size": image_size, "feat_channels": feat_channels, "skips": skips,
                       "zdim": zdim, "encoder_pass": encoder_pass, "width": width}
        self.encoder = ResUNetEncoder(feat_channels, skips=skips, width=width)
        self.heads = nn.ModuleDict({k: AngleHead(image_size // 4, zdim) for k in HEADS})

    def forward(self, img1: torch.Tensor, img2: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.encoder_pass == "separate":  # trainers/rotation_trainer.py: two encoder calls
            f1, f2 = self.encoder(img1), self.encoder(img2)
        else:
            f1, f2 = self.encoder(torch.cat([img1, img2], 0)).chunk(2, 0)
        # The volume's dot products are summed over channels: keep them in fp32 under autocast.
        with torch.autocast(f1.device.type, enabled=False):
            corr = correlation_volume(f1.float(), f2.float())
        return {k: head(corr) for k, head in self.heads.items()}


def rotation_loss(logits: dict[str, torch.Tensor], batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
    """Sum of the three heads' cross-entropies against the 360-bin labels."""
    parts = {k: F.cross_entropy(logits[k].float(), batch[f"{k}_bin"].to(logits[k].device)) for k in HEADS}
    total = sum(parts.values())
    return total, {f"loss_{k}": v.item() for k, v in parts.items()}


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
