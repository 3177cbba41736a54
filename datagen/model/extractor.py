"""Shared-weight Siamese encoder: a residual U-Net (ResUNet) over pre-activation bottleneck blocks.

The layout follows the reference model (Cai et al. 2021, after CAPS' ResUNet): a 7x7 stride-2
stem and a max-pool (H/4), three stages of pre-activation bottlenecks (H/4, H/8, H/16), two
3x3 up-convolutions back to H/4, and a 1x1 projection to `out_channels` (32) features.

`width` scales every internal width (stem, stages, decoder) for CPU-sized runs; the output
features stay `out_channels` wide, so the correlation volume and the heads are unchanged.
width=1 is the reference.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class PreActBottleneck(nn.Module):
    """BN-ReLU-conv 1x1 -> 3x3 (stride) -> 1x1 (x4 channels), identity or projected shortcut."""

    expansion = 4

    def __init__(self, in_ch: int, planes: int, stride: int = 1):
        super().__init__()
        out_ch = planes * self.expansion
        self.bn1 = nn.BatchNorm2d(in_ch)
        self.conv1 = nn.Conv2d(in_ch, planes, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out_ch, 1, bias=False)
        self.shortcut = (nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False)
                         if stride != 1 or in_ch != out_ch else None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(x))
        # Pre-activation: the projection sees the normalised input, the identity the raw one.
        skip = self.shortcut(out) if self.shortcut is not None else x
        out = self.conv1(out)
        out = self.conv2(F.relu(self.bn2(out)))
        out = self.conv3(F.relu(self.bn3(out)))
        return out + skip


def make_stage(in_ch: int, planes: int, blocks: int, stride: int) -> nn.Sequential:
    layers = []
    for s in [stride] + [1] * (blocks - 1):
        layers.append(PreActBottleneck(in_ch, planes, s))
        in_ch = planes * PreActBottleneck.expansion
    return nn.Sequential(*layers)


class ConvBNELU(nn.Sequential):
    def __init__(self, in_ch: int, out_ch: int, kernel: int):
        super().__init__(nn.Conv2d(in_ch, out_ch, kernel, padding=(kernel - 1) // 2),
                         nn.BatchNorm2d(out_ch), nn.ELU(inplace=True))


class UpConv(nn.Module):
    """Bilinear x2 upsampling, then a 3x3 conv-BN-ELU."""

    def __init__(self, in_ch: int, out_ch: int):
        super().__init__()
        self.conv = ConvBNELU(in_ch, out_ch, 3)

    def forward(self, x: torch.Tensor, size) -> torch.Tensor:
        return self.conv(F.interpolate(x, size=size, mode="bilinear", align_corners=True))


def scaled(channels: int, width: float) -> int:
    """`channels` x `width`, rounded, at least 4; width must lie in (0, 1]."""
    if not 0 < width <= 1:
        raise ValueError(f"encoder width {width} must lie in (0, 1]")
    return max(4, int(round(channels * width)))


class ResUNetEncoder(nn.Module):
    """Image (B, 3, H, W) -> features (B, out_channels, H/4, W/4); H, W multiples of 16.

    `skips=True` concatenates the encoder's H/8 and H/4 maps into the decoder (a U-Net);
    the reference's SUN360 configuration runs without them (`not_concat: True`).
    `width` scales the internal widths (64, 128, 256 planes at width 1; see `scaled`).
    """

    def __init__(self, out_channels: int = 32, blocks=(3, 3, 3), skips: bool = False, width: float = 1.0):
        super().__init__()
        self.skips = skips
        c = [scaled(n, width) for n in (64, 128, 256)]      # stem / stage planes
        e = PreActBottleneck.expansion
        self.stem = nn.Sequential(nn.Conv2d(3, c[0], 7, stride=2, padding=3, bias=False),
                                  nn.BatchNorm2d(c[0]), nn.ReLU(inplace=True),
                                  nn.MaxPool2d(3, stride=2, padding=1))          # H/4
        self.stage1 = make_stage(c[0], c[0], blocks[0], 1)                      # H/4, 4 c0 (256)
        self.stage2 = make_stage(e * c[0], c[1], blocks[1], 2)                  # H/8, 4 c1 (512)
        self.stage3 = make_stage(e * c[1], c[2], blocks[2], 2)                  # H/16, 4 c2 (1024)
        d4, d3 = 2 * c[2], 2 * c[1]                                             # decoder (512, 256)
        self.up4 = UpConv(e * c[2], d4)
        self.iconv4 = ConvBNELU(d4 + (e * c[1] if skips else 0), d4, 3)
        self.up3 = UpConv(d4, d3)
        self.iconv3 = ConvBNELU(d3 + (e * c[0] if skips else 0), d3, 3)
        self.out = ConvBNELU(d3, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1 = self.stage1(self.stem(x))
        x2 = self.stage2(x1)
        x3 = self.stage3(x2)
        y = self.up4(x3, x2.shape[-2:])
        y = self.iconv4(torch.cat([x2, y], 1) if self.skips else y)
        y = self.up3(y, x1.shape[-2:])
        y = self.iconv3(torch.cat([x1, y], 1) if self.skips else y)
        return self.out(y)
