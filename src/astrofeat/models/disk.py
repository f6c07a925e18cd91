"""HAFE-DISK (Fig. 1): DISK's U-Net whose 129-channel last layer is split into 128 L2-normalised
descriptor channels and one detection channel with the eq. (1) activation (sec. III-A-1; the paper
found eq. (1) better than DISK's sigmoid)."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from astrofeat.models.base import DenseFeatureNet
from astrofeat.models.blocks import softplus_score
from astrofeat.models.unet import UNet


@dataclass
class DiskConfig:
    """HAFE-DISK: U-Net widths (DISK's defaults) and descriptor dimension D (last layer D + 1)."""

    descriptor_dim: int = 128
    down: list[int] = field(default_factory=lambda: [16, 32, 64, 64, 64])
    up: list[int] = field(default_factory=lambda: [64, 64, 64])
    kernel_size: int = 5


class DISK(DenseFeatureNet):
    """(B, 1, H, W) -> des (B, D, H, W), det (B, 1, H, W) = eq. (1) of channel D, qlt = ones.

    ``raw=True`` also gives ``det_logits``, the detection channel before eq. (1), which DISK's cell
    softmax (eq. 8) works on.
    """

    stride = 1

    def __init__(self, cfg: DiskConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or DiskConfig()
        self.config = cfg
        self.descriptor_dim = cfg.descriptor_dim
        self.unet = UNet(1, cfg.descriptor_dim + 1, cfg.down, cfg.up, cfg.kernel_size)
        self.native_multiple = self.unet.native_multiple
        self.min_size = self.unet.min_size

    def forward(self, x: torch.Tensor, raw: bool = False) -> dict[str, torch.Tensor]:
        self.check_input(x)
        y = self.unet(x)
        d, det_logits = y[:, : self.descriptor_dim], y[:, self.descriptor_dim:]
        return self.output(d, det_logits, softplus_score(det_logits), None, None, raw)
