"""R2D2-style networks: HAFE-R2D2 (R2D2-U, Fig. 2), R2D2-VGG and the original R2D2 file loader.

Both detection heads of R2D2 — repeatability (``det``) and reliability (``qlt``) — are 1x1
convolutions fed the *squared* descriptor map (before L2 normalisation, as in R2D2), each one
channel with the eq. (1) activation (sec. III-A-1: the paper's one-channel reliability head replaces
R2D2's two-channel softmax). The original R2D2 layout (Revaud et al. 2019, "L2-Net"-like, no
pooling: each would-be stride-2 layer instead doubles the dilation of the layers after it, so every
map stays at full resolution) is :class:`R2D2VGG`; a head with two channels is a softmax whose
second channel is the score, for reading original R2D2 files (:func:`load_r2d2_original`).
"""
from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from astrofeat.models.base import DenseFeatureNet
from astrofeat.models.blocks import softplus_score
from astrofeat.models.unet import UNet

# ImageNet statistics the original R2D2 normalises its RGB input with
_RGB_MEAN = (0.485, 0.456, 0.406)
_RGB_STD = (0.229, 0.224, 0.225)


class ScoreHead(nn.Module):
    """1x1 conv on the squared descriptor map -> score in [0, 1].

    ``channels == 1``: eq. (1) of the single channel. ``channels == 2``: softmax, second channel
    (original R2D2), computed as ``sigmoid(l1 - l0)``, which is the same number.
    (B, D, H, W) -> logits (B, 1, H, W), score (B, 1, H, W).
    """

    def __init__(self, dim: int, channels: int = 1) -> None:
        super().__init__()
        if channels not in (1, 2):
            raise ValueError(f"score head needs 1 or 2 channels, got {channels}")
        self.conv = nn.Conv2d(dim, channels, 1)
        self.channels = channels

    def forward(self, squared: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u = self.conv(squared)
        if self.channels == 1:
            return u, softplus_score(u)
        logits = u[:, 1:2] - u[:, 0:1]
        return logits, torch.sigmoid(logits)


@dataclass
class R2D2UConfig:
    """HAFE-R2D2 (R2D2-U): DISK's U-Net with a ``unet_out``-channel last layer, then the R2D2 heads."""

    descriptor_dim: int = 128
    unet_out: int = 128
    down: list[int] = field(default_factory=lambda: [16, 32, 64, 64, 64])
    up: list[int] = field(default_factory=lambda: [64, 64, 64])
    kernel_size: int = 5


class R2D2U(DenseFeatureNet):
    """HAFE-R2D2 (Fig. 2): U-Net -> 1x1 conv descriptor head (L2-normalised) and repeatability /
    reliability heads fed the squared descriptors, eq. (1) each.

    (B, 1, H, W) -> des (B, D, H, W), det = repeatability (B, 1, H, W), qlt = reliability (B, 1, H, W).
    """

    stride = 1

    def __init__(self, cfg: R2D2UConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or R2D2UConfig()
        self.config = cfg
        self.descriptor_dim = cfg.descriptor_dim
        self.unet = UNet(1, cfg.unet_out, cfg.down, cfg.up, cfg.kernel_size)
        self.native_multiple = self.unet.native_multiple
        self.min_size = self.unet.min_size
        self.descriptor = nn.Conv2d(cfg.unet_out, cfg.descriptor_dim, 1)
        self.repeatability = ScoreHead(cfg.descriptor_dim, 1)
        self.reliability = ScoreHead(cfg.descriptor_dim, 1)

    def forward(self, x: torch.Tensor, raw: bool = False) -> dict[str, torch.Tensor]:
        self.check_input(x)
        d = self.descriptor(self.unet(x))
        sq = d * d
        det_logits, det = self.repeatability(sq)
        qlt_logits, qlt = self.reliability(sq)
        return self.output(d, det_logits, det, qlt_logits, qlt, raw)


@dataclass
class R2D2VGGConfig:
    """R2D2-VGG: the original R2D2 layout. ``width`` = channels of the first two layers (R2D2's
    8 * mchan = 32); ``rgb_input`` repeats the gray image to RGB and applies ImageNet normalisation
    (for original R2D2 weights); ``*_channels``: 1 = eq. (1), 2 = two-channel softmax."""

    width: int = 32
    descriptor_dim: int = 128
    rgb_input: bool = False
    repeatability_channels: int = 1
    reliability_channels: int = 1


class DilatedConv(nn.Sequential):
    """Conv2d with dilation and 'same' padding -> BatchNorm2d without affine parameters -> ReLU."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, dilation: int,
                 norm: bool = True, relu: bool = True) -> None:
        layers: list[nn.Module] = [nn.Conv2d(in_channels, out_channels, kernel_size,
                                             padding=(kernel_size - 1) * dilation // 2, dilation=dilation)]
        if norm:
            layers.append(nn.BatchNorm2d(out_channels, affine=False))
        if relu:
            layers.append(nn.ReLU())
        super().__init__(*layers)


def r2d2_layer_table(width: int = 32, dim: int = 128) -> list[tuple[int, int, int, bool, bool]]:
    """The nine layers of R2D2 as (out_channels, kernel, dilation, batch-norm, ReLU).

    3x3 convs of width w, w, 2w, 2w, 4w, 4w; the third and fifth would have stride 2 in L2-Net, so the
    dilation doubles after each of them (1, 1, 1, 2, 2, 4); L2-Net's final 8x8 conv becomes three 2x2
    convs dilated 4, 8, 16 (the first two without ReLU, the last one the raw descriptor).
    """
    w = width
    return [(w, 3, 1, True, True), (w, 3, 1, True, True), (2 * w, 3, 1, True, True), (2 * w, 3, 2, True, True),
            (4 * w, 3, 2, True, True), (4 * w, 3, 4, True, True), (4 * w, 2, 4, True, False),
            (4 * w, 2, 8, True, False), (dim, 2, 16, False, False)]


class R2D2VGG(DenseFeatureNet):
    """R2D2-VGG / R2D2-Orig: full-resolution dilated VGG-style backbone with R2D2 heads.

    (B, 1, H, W) -> des (B, D, H, W), det = repeatability (B, 1, H, W), qlt = reliability (B, 1, H, W).
    """

    stride = 1

    def __init__(self, cfg: R2D2VGGConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or R2D2VGGConfig()
        self.config = cfg
        self.descriptor_dim = cfg.descriptor_dim
        self.native_multiple = 1
        self.rgb_input = cfg.rgb_input
        if cfg.rgb_input:
            self.register_buffer("rgb_mean", torch.tensor(_RGB_MEAN).view(1, 3, 1, 1), persistent=False)
            self.register_buffer("rgb_std", torch.tensor(_RGB_STD).view(1, 3, 1, 1), persistent=False)
        layers, c = [], 3 if cfg.rgb_input else 1
        for out, k, d, bn, relu in r2d2_layer_table(cfg.width, cfg.descriptor_dim):
            layers.append(DilatedConv(c, out, k, d, bn, relu))
            c = out
        self.layers = nn.Sequential(*layers)
        self.repeatability = ScoreHead(cfg.descriptor_dim, cfg.repeatability_channels)
        self.reliability = ScoreHead(cfg.descriptor_dim, cfg.reliability_channels)

    def forward(self, x: torch.Tensor, raw: bool = False) -> dict[str, torch.Tensor]:
        self.check_input(x)
        if self.rgb_input:
            x = (x.expand(-1, 3, -1, -1) - self.rgb_mean) / self.rgb_std
        d = self.layers(x)
        sq = d * d
        det_logits, det = self.repeatability(sq)
        qlt_logits, qlt = self.reliability(sq)
        return self.output(d, det_logits, det, qlt_logits, qlt, raw)


# Original R2D2 files index their layers as one flat nn.Sequential: conv, BN, ReLU per layer, the
# 2x2 layers without ReLU, the last without BN; the heads are "clf" (reliability), "sal" (repeatability).
_ORIG_CONV = (0, 3, 6, 9, 12, 15, 18, 20, 22)
_ORIG_NORM = (1, 4, 7, 10, 13, 16, 19, 21)
_BN_KEYS = ("running_mean", "running_var", "num_batches_tracked")


def _original_key_map() -> dict[str, str]:
    """Original R2D2 state-dict key -> :class:`R2D2VGG` key."""
    m = {}
    for i, j in enumerate(_ORIG_CONV):
        m[f"ops.{j}.weight"] = f"layers.{i}.0.weight"
        m[f"ops.{j}.bias"] = f"layers.{i}.0.bias"
    for i, j in enumerate(_ORIG_NORM):
        for k in _BN_KEYS:
            m[f"ops.{j}.{k}"] = f"layers.{i}.1.{k}"
    for orig, ours in (("clf", "reliability"), ("sal", "repeatability")):
        for k in ("weight", "bias"):
            m[f"{orig}.{k}"] = f"{ours}.conv.{k}"
    return m


def load_r2d2_original(path: str | Path, device: str | torch.device = "cpu") -> R2D2VGG:
    """The 'R2D2-Orig' baseline from an original R2D2 file such as ``r2d2_WASF_N16.pt``.

    Reads tensors only (``torch.load(weights_only=True)``: a file holding code is refused, nothing in
    it runs). Accepts ``{"net": ..., "state_dict": {...}}`` or a bare state dict, with or without the
    ``module.`` prefix of DataParallel. Widths, input channels (RGB -> ImageNet-normalised gray
    replicated to RGB) and head channels are read from the tensor shapes. Returns the model in eval mode.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: R2D2 weights file not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, TypeError, AttributeError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"{path}: not a tensors-only R2D2 weights file ({first})") from None
    state = obj.get("state_dict", obj) if isinstance(obj, dict) else None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path}: expected a dict with a 'state_dict' of tensors (original R2D2 layout)")
    state = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in state.items()}
    key_map = _original_key_map()
    required = {k for k in key_map if not k.endswith("num_batches_tracked")}
    missing, unexpected = sorted(required - state.keys()), sorted(state.keys() - key_map.keys())
    if missing or unexpected:
        net = obj.get("net", "?") if isinstance(obj, dict) else "?"
        raise ValueError(f"{path}: not the R2D2 (Quad_L2Net) layout (net={net!r}); "
                         f"missing {missing[:5]}, unexpected {unexpected[:5]}")
    first, last = state["ops.0.weight"], state["ops.22.weight"]
    if first.shape[1] not in (1, 3):
        raise ValueError(f"{path}: first layer takes {first.shape[1]} channels, expected 1 (gray) or 3 (RGB)")
    cfg = R2D2VGGConfig(width=int(first.shape[0]), descriptor_dim=int(last.shape[0]), rgb_input=first.shape[1] == 3,
                        repeatability_channels=int(state["sal.weight"].shape[0]),
                        reliability_channels=int(state["clf.weight"].shape[0]))
    model = R2D2VGG(cfg)
    model.arch_name = "r2d2-orig"
    ours = model.state_dict()
    converted = {}
    for k, v in state.items():
        target = key_map[k]
        if ours[target].shape != v.shape:
            raise ValueError(f"{path}: {k} has shape {tuple(v.shape)}, the R2D2 layout with width "
                             f"{cfg.width} needs {tuple(ours[target].shape)}")
        converted[target] = v.to(ours[target].dtype)
    for k in ours:  # older files have no BN step counters
        if k.endswith("num_batches_tracked"):
            converted.setdefault(k, ours[k])
    model.load_state_dict(converted, strict=True)
    return model.to(device).eval()
