"""Shared-weight Siamese encoder: a residual U-Net (ResUNet) over pre-activation bottleneck blocks.

The layout follows the reference model (Cai et al. 2021, after CAPS' ResUNet): a 7x7 stride-2
stem and a max-pool (H/4), three stages of pre-activation bottlenecks (H/4, H/8, H/16), two
3x3 up-convolutions back to H/4, and a 1x1 projection to `out_channels` (32) features.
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


class ResUNetEncoder(nn.Module):
    """Image (B, 3, H, W) -> features (B, out_channels, H/4, W/4); H, W multiples of 16.

    `skips=True` concatenates the encoder's H/8 and H/4 maps into the decoder (a U-Net);
    the reference's SUN360 configuration runs without them (`not_concat: True`).
    """

    def __init__(self, out_channels: int = 32, blocks=(3, 3, 3), skips: bool = False):
        super().__init__()
        self.skips = skips
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False),
                                  nn.BatchNorm2d(64), nn.ReLU(inplace=True),
                                  nn.MaxPool2d(3, stride=2, padding=1))          # H/4
        self.stage1 = make_stage(64, 64, blocks[0], 1)                          # H/4, 256
        self.stage2 = make_stage(256, 128, blocks[1], 2)                        # H/8, 512
        self.stage3 = make_stage(512, 256, blocks[2], 2)                        # H/16, 1024
        self.up4 = UpConv(1024, 512)
        self.iconv4 = ConvBNELU(512 + (512 if skips else 0), 512, 3)
        self.up3 = UpConv(512, 256)
        self.iconv3 = ConvBNELU(256 + (256 if skips else 0), 256, 3)
        self.out = ConvBNELU(256, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1 = self.stage1(self.stem(x))
        x2 = self.stage2(x1)
        x3 = self.stage3(x2)
        y = self.up4(x3, x2.shape[-2:])
        y = self.iconv4(torch.cat([x2, y], 1) if self.skips else y)
        y = self.up3(y, x1.shape[-2:])
        y = self.iconv3(torch.cat([x1, y], 1) if self.skips else y)
        return self.out(y)
