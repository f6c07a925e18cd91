"""LAFE, the light-weight asteroid feature extractor (sec. III-B-1, Fig. 3).

Grayscale input; a MobileNetV2 / MobileNetV3-Large / EfficientNet-B0 backbone truncated at stride 8
with its last layer widened (32 -> 64 for MobileNetV2, 40 -> 72 for the others); two heads on the
stride-8 map:

- detection: one 1x1 conv to 64 = 8 x 8 channels, eq. (1), pixel-shuffle to full resolution
  (no hidden layer and no "no-detection" channel, unlike SuperPoint / HF-Net);
- descriptor: one GIRB (128 channels, expansion 6, squeeze-excitation if ``desc_se``) and a 1x1 conv
  to D = 128 channels, L2-normalised at stride 8. The dense descriptor map is never upsampled
  inside the network: callers sample it at keypoints (bilinear, then L2-normalise).

``fine=True`` (not in the paper) adds a stride-4 decoder, :class:`FineDecoder`; the descriptor map is
then at stride 4.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from astrofeat.models.backbones import BACKBONES, STRIDE4_STEMS, build_truncated
from astrofeat.models.base import DenseFeatureNet
from astrofeat.models.blocks import ACTIVATIONS, GIRB, ConvNormAct, GIRBConfig, make_divisible, softplus_score

DET_HEADS = ("conv", "girb", "s4place")


def blur_kernel(b: float, channels: int) -> torch.Tensor:
    """The depthwise ``(channels, 1, 3, 3)`` kernel of ``[b, 1 - 2b, b]`` along each axis (outer product)."""
    k = torch.tensor([b, 1.0 - 2.0 * b, b], dtype=torch.float32)
    return torch.outer(k, k).expand(channels, 1, 3, 3).contiguous()


def blur3(x: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """``x (B, C, h, w)`` filtered by the depthwise ``kernel (C, 1, 3, 3)``, edges replicated (so a constant
    map stays constant)."""
    return F.conv2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), kernel.to(x.dtype), groups=x.shape[1])


class FineDecoder(nn.Module):
    """A stride-4 decoder step (not in the paper; session 19, issue 14: the student lost ~5 points of
    validation M-Score in its descriptors and ~3 in the place of its keypoints inside the 8x8 cell, both
    below the stride-8 map's resolution). The stem's map ``f4 (B, C4, H/4, W/4)`` and the stride-8 map ``f
    (B, C, H/8, W/8)`` meet as in a U-Net decoder,

        h = dw3x3( hardswish( BN( 1x1(f4) + up2( 1x1(f) ) ) ) ),   (B, E, H/4, W/4)

    and two zero-initialised 1x1 convs of ``h`` add (i) a stride-4 residual to the descriptor map, ``des =
    up2(des_8) + 1x1(h)`` (B, D, H/4, W/4), and (ii) a logit offset to each pixel of its 4x4 stride-4 cell
    (pixel-shuffled, as ``det_head="s4place"``). Both start at zero, so a trained stride-8 LAFE starts as its
    descriptor map read through a 2x bilinear upsampling (the same map to the interpolation order) and the
    same detection map."""

    def __init__(self, c4: int, c: int, descriptor_dim: int, width: int) -> None:
        super().__init__()
        self.lateral = nn.Conv2d(c4, width, 1, bias=False)
        self.top = nn.Conv2d(c, width, 1, bias=False)
        self.norm = nn.BatchNorm2d(width)
        self.act = nn.Hardswish()
        self.depthwise = ConvNormAct(width, width, 3, groups=width, activation="hardswish")
        self.descriptor = nn.Conv2d(width, descriptor_dim, 1)
        self.place = nn.Conv2d(width, 16, 1)
        for conv in (self.descriptor, self.place):
            nn.init.zeros_(conv.weight)
            nn.init.zeros_(conv.bias)

    def hidden(self, f4: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """``h (B, E, H/4, W/4)`` from the stem's map and the stride-8 map."""
        up = F.interpolate(self.top(f), size=f4.shape[-2:], mode="bilinear", align_corners=False)
        return self.depthwise(self.act(self.norm(self.lateral(f4) + up)))

    def forward(self, f4: torch.Tensor, f: torch.Tensor, des8: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(des (B, D, H/4, W/4), place logits (B, 1, H, W))`` from the two maps and the stride-8 descriptors."""
        h = self.hidden(f4, f)
        des = F.interpolate(des8, size=f4.shape[-2:], mode="bilinear", align_corners=False) + self.descriptor(h)
        return des, F.pixel_shuffle(self.place(h), 4)


@dataclass
class LafeConfig:
    """LAFE: ``backbone`` in {mn2, mn3, en0} and ``desc_se`` are the two searched choices (Table 6);
    the descriptor-head GIRB has ``desc_channels`` outputs, expansion ``desc_expansion``, kernel
    ``desc_kernel`` and activation ``desc_activation`` (Fig. 4: hard-swish or ReLU6). ``stem``:
    ``"backbone"`` (the paper's: the backbone's own stem and blocks) or ``"s4"`` (not in the paper: a
    6x6 stride-4 convolution of ``stem_channels`` channels and a 3x3 projection in place of everything
    up to stride 4, :class:`~astrofeat.models.backbones.Stride4Stem`) or ``"s4dw"`` (that stem with its 3x3
    projection factored into depthwise + 1x1, ~4 ms less at 512² on one core). ``det_head``: ``"conv"`` (the
    paper's single 1x1 conv) or ``"girb"`` (not in the paper: a residual GIRB of expansion
    ``det_expansion``, 3x3, hard-swish, before that conv, so each cell's 64 scores see its neighbours;
    its projection's BN scale starts at 0, so the block starts as the identity and a trained ``conv``
    LAFE can start it, :meth:`LAFE.new_modules`) or ``"s4place"`` (not in the paper: with a stride-4 stem, a 1x1
    conv of the stem's map adds a logit offset to each pixel of its 4x4 cell, for the place of the keypoint
    inside the 8x8 cell; zero-initialised, so a trained ``conv`` LAFE starts it unchanged). ``desc_context``
    (not in the paper): the descriptor head reads the stride-8 map plus a stride-16 context of it (3x3
    depthwise stride 2, hard-swish, 1x1, BN, bilinear upsampling), so each cell's descriptor sees about twice
    the image extent, for scale changes; the BN scale starts at 0, so a LAFE without it starts unchanged.
    ``fine`` (not in the paper; needs a stride-4 stem and ``det_head="conv"``): the stride-4 decoder
    :class:`FineDecoder` of width ``fine_width``; the descriptor map's stride becomes 4. ``desc_blur`` (not in
    the paper; a fixed filter, no weights): the stride-8 descriptor map (before normalisation) is smoothed by
    the separable kernel ``[b, 1 - 2b, b]`` (edges replicated); ``b = 1/8`` is what averaging the bilinearly
    read map over each 8x8 cell does (``tools/val_score.py --pool 8``). ``input_norm`` (not in the paper; no
    weights): ``"lit_mean"`` scales each input image by ``input_norm_level / m``, ``m`` the mean of its pixels
    above ``input_norm_floor`` (the lit surface; an image without such pixels is left as it is), so the network is
    exactly invariant to an exposure gain, as the InstanceNorm U-Net teachers are; :func:`lit_mean_scale`."""

    backbone: str = "mn3"
    desc_se: bool = False
    descriptor_dim: int = 128
    desc_channels: int = 128
    desc_expansion: int = 6
    desc_kernel: int = 3
    desc_activation: str = "hardswish"
    stem: str = "backbone"
    stem_channels: int = 48
    det_head: str = "conv"
    det_expansion: int = 3
    desc_context: bool = False
    fine: bool = False
    fine_width: int = 32
    desc_blur: float = 0.0
    input_norm: str = "none"
    input_norm_level: float = 0.5
    input_norm_floor: float = 0.05


INPUT_NORMS = ("none", "lit_mean")


def lit_mean_scale(x: torch.Tensor, level: float, floor: float) -> torch.Tensor:
    """``x (B, 1, H, W)`` times ``level / m`` per image, ``m`` the mean of its pixels above ``floor`` (in float32;
    an image with none is returned unchanged): a gain ``g x`` gives the same output as ``x`` while no pixel crosses
    ``floor``."""
    xf = x.float()
    lit = (xf > floor).to(xf.dtype)
    count = lit.sum(dim=(1, 2, 3), keepdim=True)
    mean = (xf * lit).sum(dim=(1, 2, 3), keepdim=True) / count.clamp_min(1.0)
    scale = torch.where(count > 0, level / mean.clamp_min(floor), torch.ones_like(mean))
    return (xf * scale).to(x.dtype)


def descriptor_girb(backbone: str, c_in: int, cfg: LafeConfig) -> GIRBConfig:
    """The descriptor head's GIRB; its squeeze-excitation (if any) follows the backbone family's rule
    (EfficientNet: max(1, C_in // 4), SiLU, sigmoid; otherwise MobileNetV3's make_divisible(exp / 4, 8),
    ReLU, hard-sigmoid)."""
    exp = c_in * cfg.desc_expansion
    if not cfg.desc_se:
        se = (0, "relu", "hardsigmoid")
    elif backbone == "en0":
        se = (max(1, c_in // 4), "silu", "sigmoid")
    else:
        se = (make_divisible(exp / 4, 8), "relu", "hardsigmoid")
    return GIRBConfig(c_in, exp, cfg.desc_channels, cfg.desc_kernel, 1, cfg.desc_activation, *se)


class LAFE(DenseFeatureNet):
    """(B, 1, H, W) -> des (B, D, H/8, W/8) (H/4 with ``fine``), det (B, 1, H, W), qlt = ones (B, 1, H, W)."""

    stride = 8
    cell = 8

    def __init__(self, cfg: LafeConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or LafeConfig()
        if cfg.backbone not in BACKBONES:
            raise ValueError(f"LAFE backbone {cfg.backbone!r} not in {BACKBONES}")
        if cfg.desc_activation not in ACTIVATIONS:
            raise ValueError(f"LAFE desc_activation {cfg.desc_activation!r} not in {ACTIVATIONS}")
        self.config = cfg
        self.descriptor_dim = cfg.descriptor_dim
        self.native_multiple = self.stride
        self.backbone = build_truncated(cfg.backbone, in_channels=1, stride=self.stride, stem=cfg.stem,
                                        stem_channels=cfg.stem_channels)
        c = self.backbone.out_channels
        if cfg.det_head not in DET_HEADS:
            raise ValueError(f"LAFE det_head {cfg.det_head!r} not in {DET_HEADS}")
        self.det_block = nn.Identity()
        if cfg.det_head == "girb":
            self.det_block = GIRB(GIRBConfig(c, c * cfg.det_expansion, c, 3, 1, "hardswish", 0, "relu", "hardsigmoid"))
            nn.init.zeros_(self.det_block.project[1].weight)  # residual branch off: the block starts as the identity
        self.detector = nn.Conv2d(c, self.cell * self.cell, 1)
        self.place4 = None
        if cfg.det_head == "s4place":
            if cfg.stem not in STRIDE4_STEMS:
                raise ValueError(f"LAFE det_head='s4place' reads the stride-4 stem's map: needs a stem of "
                                 f"{STRIDE4_STEMS}, got {cfg.stem!r}")
            c4 = self.backbone[0][-1].num_features  # the stem's last BN: its output width
            self.place4 = nn.Conv2d(c4, 16, 1)  # a logit offset per pixel of each 4x4 stride-4 cell
            nn.init.zeros_(self.place4.weight)
            nn.init.zeros_(self.place4.bias)  # starts as the conv head exactly
        self.context = None
        if cfg.desc_context:
            self.context = nn.Sequential(ConvNormAct(c, c, 3, 2, groups=c, activation="hardswish"),
                                         ConvNormAct(c, c, 1, activation="none"))
            nn.init.zeros_(self.context[1][1].weight)  # the context starts switched off
        self.descriptor = nn.Sequential(GIRB(descriptor_girb(cfg.backbone, c, cfg)),
                                        nn.Conv2d(cfg.desc_channels, cfg.descriptor_dim, 1))
        if cfg.input_norm not in INPUT_NORMS:
            raise ValueError(f"LAFE input_norm {cfg.input_norm!r} not in {INPUT_NORMS}")
        if cfg.input_norm != "none" and not (cfg.input_norm_level > 0 and 0 <= cfg.input_norm_floor < 1):
            raise ValueError(f"LAFE input_norm_level must be > 0 and input_norm_floor in [0, 1), got "
                             f"{cfg.input_norm_level}, {cfg.input_norm_floor}")
        if not 0.0 <= cfg.desc_blur < 0.5:
            raise ValueError(f"LAFE desc_blur must be in [0, 0.5), got {cfg.desc_blur}")
        if cfg.desc_blur:  # fixed, not a weight: not in the state dict, so any LAFE's weights load
            self.register_buffer("blur", blur_kernel(cfg.desc_blur, cfg.descriptor_dim), persistent=False)
        self.fine = None
        if cfg.fine:
            if cfg.stem not in STRIDE4_STEMS or cfg.det_head != "conv":
                raise ValueError(f"LAFE fine=True reads the stride-4 stem's map and adds its own place offsets: "
                                 f"needs a stem of {STRIDE4_STEMS} and det_head='conv', got stem={cfg.stem!r}, "
                                 f"det_head={cfg.det_head!r}")
            c4 = self.backbone[0][-1].num_features
            self.fine = FineDecoder(c4, c, cfg.descriptor_dim, cfg.fine_width)
            self.stride = 4  # the descriptor map's; detection keeps its 8x8 cells (``cell``)

    def new_modules(self) -> tuple[str, ...]:
        """State-dict prefixes a ``train.init`` start may lack: modules of this config that start as the
        identity (``det_block`` with ``det_head="girb"``), so a LAFE without them starts the same function."""
        new = {"girb": ("det_block.",), "s4place": ("place4.",)}.get(self.config.det_head, ())
        return new + (("context.",) if self.config.desc_context else ()) + (("fine.",) if self.config.fine else ())

    @property
    def sparse_descriptors(self) -> bool:
        """Whether ``forward(sparse=True)`` applies: with the stride-4 decoder, extraction computes the
        descriptors at the keypoints (extract/fine.py) instead of reading a dense stride-4 map."""
        return self.fine is not None

    def descriptor_residual(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The decoder's 1x1 descriptor residual as ``(W (D, E), b (D,))``, detached (needs ``fine``)."""
        conv = self.fine.descriptor
        return conv.weight.detach()[:, :, 0, 0], conv.bias.detach()

    def descriptor_map(self, g: torch.Tensor) -> torch.Tensor:
        """The raw stride-8 descriptors ``(B, D, H/8, W/8)`` of the head's input ``g``, with ``desc_blur``'s
        filter if set: the map extraction reads (before the L2 normalisation and any ``fine`` residual)."""
        des = self.descriptor(g)
        return blur3(des, self.blur) if self.config.desc_blur else des

    def forward(self, x: torch.Tensor, raw: bool = False, sparse: bool = False) -> dict[str, torch.Tensor]:
        """The contract's maps (``raw``: the losses' dict). ``sparse`` (with ``fine``; inference): no dense
        stride-4 descriptor map but what :func:`~astrofeat.extract.fine.fine_descriptors` reads at keypoints,
        ``det``, ``qlt``, ``coarse`` = the raw stride-8 map ``(B, D, H/8, W/8)`` and ``hidden`` = the decoder's
        ``h (B, E, H/4, W/4)``."""
        self.check_input(x)
        if self.config.input_norm == "lit_mean":
            x = lit_mean_scale(x, self.config.input_norm_level, self.config.input_norm_floor)
        f = f4 = self.backbone[0](x)  # the stem's map; (B, C4, H/4, W/4) for a stride-4 stem
        for block in list(self.backbone)[1:]:
            f = block(f)
        det_logits = F.pixel_shuffle(self.detector(self.det_block(f)), self.cell)  # (B, 64, h, w) -> (B, 1, 8h, 8w)
        if self.place4 is not None:
            det_logits = det_logits + F.pixel_shuffle(self.place4(f4), 4)
        g = f
        if self.context is not None:  # (B, C, H/16, W/16) -> (B, C, H/8, W/8), added to the head's input
            g = f + F.interpolate(self.context(f), size=f.shape[-2:], mode="bilinear", align_corners=False)
        des = self.descriptor_map(g)
        if self.fine is not None and sparse:
            h = self.fine.hidden(f4, f)
            det = softplus_score(det_logits + F.pixel_shuffle(self.fine.place(h), 4))
            return {"det": det, "qlt": torch.ones_like(det), "coarse": des, "hidden": h}
        if self.fine is not None:  # (B, D, H/4, W/4) and a logit offset per pixel of each 4x4 cell
            des, place = self.fine(f4, f, des)
            det_logits = det_logits + place
        return self.output(des, det_logits, softplus_score(det_logits), None, None, raw)
