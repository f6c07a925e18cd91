"""MobileNetV2 1.0, MobileNetV3-Large 1.0 and EfficientNet-B0 as lists of GIRB configurations.

The paper notes (sec. III-B-1, Fig. 4) that all three lightweight backbones are instances of one
generalized inverted residual block; here each is a :class:`BackboneSpec` (stem + GIRB list + head)
and one builder makes either the complete reference classifier (:func:`build_classifier`, used to
check the specs against the published parameter counts) or the stride-8 truncated, widened feature
extractor that LAFE uses (:func:`build_truncated`).

Reference block tables: MobileNetV2 (Sandler et al. 2018, Table 2), MobileNetV3-Large (Howard et al.
2019, Table 1), EfficientNet-B0 (Tan & Le 2019, Table 1). Conventions that change the parameter count
and follow the widely used reference implementations: BatchNorm after every convolution (convolutions
without bias); MobileNetV3 SE width ``make_divisible(expanded / 4, 8)`` with ReLU and hard-sigmoid;
EfficientNet SE width ``max(1, C_in // 4)`` with SiLU and sigmoid.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import nn

from astrofeat.models.blocks import GIRB, ConvNormAct, GIRBConfig, make_activation, make_divisible

BACKBONES = ("mn2", "mn3", "en0")


@dataclass(frozen=True)
class BackboneSpec:
    """A whole lightweight network: 3x3 stride-2 stem, GIRB list, 1x1 head conv, classifier.

    ``classifier_hidden`` > 0 adds MobileNetV3's hidden linear layer (with ``classifier_activation``).
    ``lafe_width`` is the widened output of the last stride-8 block that LAFE uses (sec. III-B-1).
    """

    name: str
    stem_channels: int
    stem_activation: str
    blocks: tuple[GIRBConfig, ...]
    head_channels: int
    head_activation: str
    classifier_hidden: int
    classifier_activation: str
    lafe_width: int


def _stages(rows, stem: int, activation: str, se_rule=None, se_style: tuple[str, str] = ("silu", "sigmoid")
            ) -> tuple[GIRBConfig, ...]:
    """Expand (expansion t, channels c, repeats n, stride s, kernel k, se) stage rows into GIRB configs;
    ``se_rule(c_in, expanded)`` gives the SE width, ``se_style`` its (inner activation, gate)."""
    blocks, c_in = [], stem
    for t, c, n, s, k, se in rows:
        for i in range(n):
            exp = c_in * t
            se_ch = se_rule(c_in, exp) if se else 0
            blocks.append(GIRBConfig(c_in, exp, c, k, s if i == 0 else 1, activation, se_ch, *se_style))
            c_in = c
    return tuple(blocks)


def mobilenet_v2() -> BackboneSpec:
    """MobileNetV2 1.0: 17 inverted residual blocks, ReLU6, no SE; 3,504,872 parameters as a classifier."""
    rows = [  # t, c, n, s, k, se
        (1, 16, 1, 1, 3, False), (6, 24, 2, 2, 3, False), (6, 32, 3, 2, 3, False), (6, 64, 4, 2, 3, False),
        (6, 96, 3, 1, 3, False), (6, 160, 3, 2, 3, False), (6, 320, 1, 1, 3, False),
    ]
    return BackboneSpec("mn2", 32, "relu6", _stages(rows, 32, "relu6"), 1280, "relu6", 0, "none", lafe_width=64)


def mobilenet_v3_large() -> BackboneSpec:
    """MobileNetV3-Large 1.0 (Howard et al. 2019, Table 1); 5,483,032 parameters as a classifier."""
    def se(exp: int) -> int:
        return make_divisible(exp / 4, 8)

    rows = [  # c_in, kernel, expanded, c_out, se, activation, stride
        (16, 3, 16, 16, False, "relu", 1), (16, 3, 64, 24, False, "relu", 2), (24, 3, 72, 24, False, "relu", 1),
        (24, 5, 72, 40, True, "relu", 2), (40, 5, 120, 40, True, "relu", 1), (40, 5, 120, 40, True, "relu", 1),
        (40, 3, 240, 80, False, "hardswish", 2), (80, 3, 200, 80, False, "hardswish", 1),
        (80, 3, 184, 80, False, "hardswish", 1), (80, 3, 184, 80, False, "hardswish", 1),
        (80, 3, 480, 112, True, "hardswish", 1), (112, 3, 672, 112, True, "hardswish", 1),
        (112, 5, 672, 160, True, "hardswish", 2), (160, 5, 960, 160, True, "hardswish", 1),
        (160, 5, 960, 160, True, "hardswish", 1),
    ]
    blocks = tuple(GIRBConfig(ci, e, co, k, s, act, se(e) if use_se else 0, "relu", "hardsigmoid")
                   for ci, k, e, co, use_se, act, s in rows)
    return BackboneSpec("mn3", 16, "hardswish", blocks, 960, "hardswish", 1280, "hardswish", lafe_width=72)


def efficientnet_b0() -> BackboneSpec:
    """EfficientNet-B0 (Tan & Le 2019, Table 1): MBConv = GIRB with SE everywhere and SiLU (swish);
    5,288,548 parameters as a classifier."""
    rows = [  # t, c, n, s, k, se
        (1, 16, 1, 1, 3, True), (6, 24, 2, 2, 3, True), (6, 40, 2, 2, 5, True), (6, 80, 3, 2, 3, True),
        (6, 112, 3, 1, 5, True), (6, 192, 4, 2, 5, True), (6, 320, 1, 1, 3, True),
    ]
    blocks = _stages(rows, 32, "silu", se_rule=lambda c_in, exp: max(1, c_in // 4))
    return BackboneSpec("en0", 32, "silu", blocks, 1280, "silu", 0, "none", lafe_width=72)


def backbone_spec(name: str) -> BackboneSpec:
    """The spec of ``mn2`` (MobileNetV2), ``mn3`` (MobileNetV3-Large) or ``en0`` (EfficientNet-B0)."""
    specs = {"mn2": mobilenet_v2, "mn3": mobilenet_v3_large, "en0": efficientnet_b0}
    if name not in specs:
        raise ValueError(f"unknown backbone {name!r}; expected one of {BACKBONES}")
    return specs[name]()


class ReferenceClassifier(nn.Module):
    """The complete published network: stem, GIRBs, head conv, global pool, classifier.

    (B, in_channels, H, W) -> (B, num_classes) logits. Exists to check the GIRB specs against the
    reference parameter counts; astrofeat never trains it.
    """

    def __init__(self, spec: BackboneSpec, num_classes: int = 1000, in_channels: int = 3,
                 dropout: float = 0.2) -> None:
        super().__init__()
        last = spec.blocks[-1].out_channels
        self.features = nn.Sequential(
            ConvNormAct(in_channels, spec.stem_channels, 3, 2, activation=spec.stem_activation),
            *(GIRB(b) for b in spec.blocks),
            ConvNormAct(last, spec.head_channels, 1, activation=spec.head_activation),
        )
        layers: list[nn.Module] = []
        width = spec.head_channels
        if spec.classifier_hidden:
            layers += [nn.Linear(width, spec.classifier_hidden), make_activation(spec.classifier_activation)]
            width = spec.classifier_hidden
        self.classifier = nn.Sequential(*layers, nn.Dropout(dropout), nn.Linear(width, num_classes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.classifier(self.features(x).mean(dim=(2, 3)))


def build_classifier(name: str, num_classes: int = 1000, in_channels: int = 3) -> ReferenceClassifier:
    """The complete reference network ``name`` (``mn2``, ``mn3``, ``en0``) with a classifier."""
    return ReferenceClassifier(backbone_spec(name), num_classes, in_channels)


def truncated_blocks(spec: BackboneSpec, stride: int = 8, last_width: int | None = None) -> tuple[GIRBConfig, ...]:
    """The GIRBs of ``spec`` up to output stride ``stride`` (the stem counts as stride 2), with the
    output of the last block widened to ``last_width`` (default ``spec.lafe_width``, sec. III-B-1).

    For MobileNetV2 and stride 8 these are HF-Net's "first seven layers" (stem + 6 blocks).
    """
    total, kept = 2, []
    for b in spec.blocks:
        if total * b.stride > stride:
            break
        total *= b.stride
        kept.append(b)
    if total != stride:
        raise ValueError(f"{spec.name}: cannot truncate at stride {stride} (reached {total})")
    kept[-1] = replace(kept[-1], out_channels=last_width or spec.lafe_width)
    return tuple(kept)


STRIDE4_STEMS = ("s4", "s4dw")  # Stride4Stem in place of the stem and the blocks up to stride 4
STEMS = ("backbone", *STRIDE4_STEMS)


class Stride4Stem(nn.Sequential):
    """A stride-4 stem in one step: 6x6 convolution, stride 4 (BN, hard-swish) to ``hidden`` channels,
    then a 3x3 convolution (BN, linear, as a GIRB's projection) to ``out_channels``: 14 px of
    receptive field (the replaced MobileNetV3 layers: 19); with a 1x1 projection the stem fitted the old
    stride-4 features to a relative error of 0.66 instead of 0.50 (``astrofeat stem-transfer``, 1500 steps).
    ``separable=True`` (``stem="s4dw"``) factors that 3x3 convolution into a 3x3 depthwise one (BN,
    hard-swish) and a 1x1 projection (BN): the same receptive field for 1/7 of the multiplications (the
    dense 3x3 was 170 M of LAFE's ~0.5 G multiply-adds at 512² and 4.5 of its 15 ms in ONNX Runtime).
    (B, C_in, H, W) -> (B, out_channels, H/4, W/4).

    It stands in for a backbone's stem and every block up to stride 4 (MobileNetV3-Large: the stem
    and three GIRBs, whose 16- and 64-channel maps at H/2 are ~40 % of LAFE's time at 512² on a CPU
    although they hold 5 % of its weights): no tensor is ever larger than the input image, and the
    4x4 pixel blocks are read once. Padding 2 centres output ``i`` at input pixel ``4 i + 0.5``, next to
    the backbone stem's ``4 i``, so the stride-8 blocks after it see the geometry they were trained on.
    """

    def __init__(self, in_channels: int, hidden: int, out_channels: int, separable: bool = False) -> None:
        first = (nn.Conv2d(in_channels, hidden, 6, 4, 2, bias=False), nn.BatchNorm2d(hidden), make_activation("hardswish"))
        if separable:
            rest = (nn.Conv2d(hidden, hidden, 3, 1, 1, groups=hidden, bias=False), nn.BatchNorm2d(hidden),
                    make_activation("hardswish"), nn.Conv2d(hidden, out_channels, 1, bias=False), nn.BatchNorm2d(out_channels))
        else:
            rest = (nn.Conv2d(hidden, out_channels, 3, 1, 1, bias=False), nn.BatchNorm2d(out_channels))
        super().__init__(*first, *rest)


def stride4_split(blocks: tuple[GIRBConfig, ...]) -> int:
    """Index of the first of ``blocks`` (after the stride-2 stem) that takes the map below stride 4."""
    total = 2
    for i, b in enumerate(blocks):
        if total * b.stride > 4:
            return i
        total *= b.stride
    raise ValueError("the backbone never goes below stride 4")


class TruncatedBackbone(nn.Sequential):
    """Stem + the GIRBs of :func:`truncated_blocks`: (B, in_channels, H, W) -> (B, C, H/8, W/8).

    ``stem="backbone"``: the network's own 3x3 stride-2 stem and all its blocks (the paper's LAFE);
    ``stem="s4"``: a :class:`Stride4Stem` of ``stem_channels`` hidden channels in place of the stem and
    the blocks up to stride 4 (``self.first_block`` = index of the first backbone block kept); ``"s4dw"``:
    the same with its 3x3 projection factored (``Stride4Stem(separable=True)``)."""

    def __init__(self, name: str, in_channels: int = 1, stride: int = 8, last_width: int | None = None,
                 stem: str = "backbone", stem_channels: int = 48) -> None:
        if stem not in STEMS:
            raise ValueError(f"unknown stem {stem!r}; expected one of {STEMS}")
        spec = backbone_spec(name)
        blocks = truncated_blocks(spec, stride, last_width)
        if stem in STRIDE4_STEMS:
            first = stride4_split(blocks)
            if first == 0:
                raise ValueError(f"{name}: no block at stride 2-4 for the {stem} stem to replace")
            head = Stride4Stem(in_channels, stem_channels, blocks[first - 1].out_channels, separable=stem == "s4dw")
        else:
            first = 0
            head = ConvNormAct(in_channels, spec.stem_channels, 3, 2, activation=spec.stem_activation)
        super().__init__(head, *(GIRB(b) for b in blocks[first:]))
        self.spec = spec
        self.stride = stride
        self.first_block = first
        self.out_channels = blocks[-1].out_channels


def build_truncated(name: str, in_channels: int = 1, stride: int = 8, last_width: int | None = None,
                    stem: str = "backbone", stem_channels: int = 48) -> TruncatedBackbone:
    """LAFE's backbone: ``name`` truncated at ``stride``, last layer widened (sec. III-B-1); ``stem``
    as :class:`TruncatedBackbone`."""
    return TruncatedBackbone(name, in_channels, stride, last_width, stem, stem_channels)
