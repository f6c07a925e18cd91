"""The U-Net backbone of DISK, shared by HAFE-DISK and HAFE-R2D2 (sec. III-A-1, Figs. 1–2).

One 5x5 convolution per block in pre-activation order (instance norm -> PReLU -> conv, as DISK's
U-Net), 2x2 average pooling down, bilinear x2 up, skip connections by concatenation. The first,
full-resolution block is a bare convolution on the image; then four down-blocks and four up-blocks.

Default widths are DISK's own: ``down = [16, 32, 64, 64, 64]`` (the full-resolution block and the
four down-blocks), ``up = [64, 64, 64]`` plus the last layer (128 for R2D2-U, 129 for DISK); that is
1,092,369 parameters with the 129-channel last layer (DISK reports 1.1 M). Instance norm has no
affine parameters, as in DISK.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn


class PreActConv(nn.Sequential):
    """InstanceNorm2d -> PReLU (per channel) -> Conv2d (bias, 'same' padding); or a bare conv."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, bare: bool = False) -> None:
        layers: list[nn.Module] = [] if bare else [nn.InstanceNorm2d(in_channels), nn.PReLU(in_channels)]
        super().__init__(*layers, nn.Conv2d(in_channels, out_channels, kernel_size, padding=kernel_size // 2))


class UNet(nn.Module):
    """DISK's U-Net: (B, in_channels, H, W) -> (B, out_channels, H, W), raw last-layer output.

    ``down``: widths of the full-resolution block and the down-blocks (each halves the size);
    ``up``: widths of all up-blocks but the last, whose width is ``out_channels``.
    H and W must be multiples of 8; sizes that are not multiples of ``2 ** len(down-blocks)`` (16 by
    default) are padded by edge replication on the bottom/right and cropped back after the network.
    The smallest size is ``min_size`` (32 by default: instance norm needs a 2x2 deepest map).
    """

    def __init__(self, in_channels: int = 1, out_channels: int = 128, down: Sequence[int] = (16, 32, 64, 64, 64),
                 up: Sequence[int] = (64, 64, 64), kernel_size: int = 5) -> None:
        super().__init__()
        down, up = list(down), list(up)
        if len(down) < 2 or len(up) != len(down) - 2:
            raise ValueError(f"UNet: need len(up) == len(down) - 2 (one up-block per down-block, the last "
                             f"of width out_channels); got down={down}, up={up}")
        if kernel_size % 2 != 1:
            raise ValueError(f"UNet: kernel_size must be odd, got {kernel_size}")
        self.first = PreActConv(in_channels, down[0], kernel_size, bare=True)
        self.down = nn.ModuleList(PreActConv(a, b, kernel_size) for a, b in zip(down[:-1], down[1:]))
        widths = up + [out_channels]
        below = down[-1]
        self.up = nn.ModuleList()
        for skip, width in zip(reversed(down[:-1]), widths):
            self.up.append(PreActConv(below + skip, width, kernel_size))
            below = width
        self.native_multiple = 2 ** len(self.down)
        # instance norm needs more than one pixel at the deepest level
        self.min_size = 2 * self.native_multiple
        self.out_channels = out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2], x.shape[-1]
        m = self.native_multiple
        x = F.pad(x, (0, (-w) % m, 0, (-h) % m), mode="replicate")
        skips = [self.first(x)]
        for block in self.down:
            skips.append(block(F.avg_pool2d(skips[-1], 2)))
        y = skips.pop()
        for block in self.up:
            # scale_factor (not size=): keeps the channel count known to the TorchScript ONNX exporter
            y = F.interpolate(y, scale_factor=2.0, mode="bilinear", align_corners=False)
            y = block(torch.cat([y, skips.pop()], dim=1))
        return y[:, :, :h, :w]
