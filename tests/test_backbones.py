"""GIRB, SE, eq. (1) and the MobileNetV2 / MobileNetV3-Large / EfficientNet-B0 GIRB specs."""
from __future__ import annotations

import math

import pytest
import torch

from astrofeat.models.backbones import (Stride4Stem, backbone_spec, build_classifier, build_truncated, stride4_split,
                                        truncated_blocks)
from astrofeat.models.blocks import GIRB, GIRBConfig, SqueezeExcitation, make_divisible, softplus_score
from astrofeat.models.profile import count_parameters

torch.set_num_threads(2)

# the counts torchvision's mobilenet_v2(), mobilenet_v3_large() and efficientnet_b0() report
REFERENCE_PARAMETERS = {"mn2": 3_504_872, "mn3": 5_483_032, "en0": 5_288_548}


@pytest.mark.parametrize("name", sorted(REFERENCE_PARAMETERS))
def test_reference_classifier_parameter_count_exact(name: str) -> None:
    model = build_classifier(name, num_classes=1000, in_channels=3).eval()
    assert count_parameters(model) == REFERENCE_PARAMETERS[name]
    with torch.no_grad():
        assert model(torch.rand(1, 3, 64, 64)).shape == (1, 1000)


def test_reference_block_tables() -> None:
    mn2, mn3, en0 = (backbone_spec(n).blocks for n in ("mn2", "mn3", "en0"))
    assert (len(mn2), len(mn3), len(en0)) == (17, 15, 16)
    assert not any(b.se_channels for b in mn2) and all(b.activation == "relu6" for b in mn2)
    assert all(b.se_channels and b.activation == "silu" and b.se_gate == "sigmoid" for b in en0)
    # MobileNetV3 SE width: make_divisible(expanded / 4, 8); EfficientNet: max(1, C_in // 4)
    assert [b.se_channels for b in mn3 if b.se_channels] == [24, 32, 32, 120, 168, 168, 240, 240]
    assert [b.se_channels for b in en0[:4]] == [8, 4, 6, 6]
    assert sum(b.residual for b in mn2) == 10


@pytest.mark.parametrize("name, blocks, width", [("mn2", 6, 64), ("mn3", 6, 72), ("en0", 5, 72)])
def test_truncated_backbone_stride8_and_widened(name: str, blocks: int, width: int) -> None:
    cfgs = truncated_blocks(backbone_spec(name))
    assert len(cfgs) == blocks  # MobileNetV2: stem + 6 blocks = HF-Net's "first seven layers"
    assert cfgs[-1].out_channels == width and not cfgs[-1].residual
    net = build_truncated(name, in_channels=1).eval()
    assert net[0][0].in_channels == 1  # grayscale stem
    with torch.no_grad():
        assert net(torch.rand(2, 1, 64, 72)).shape == (2, width, 8, 9)


@pytest.mark.parametrize("name, first, c4", [("mn2", 3, 24), ("mn3", 3, 24), ("en0", 3, 24)])
def test_stride4_stem_replaces_everything_up_to_stride_4(name: str, first: int, c4: int) -> None:
    """stem="s4": one 6x6 stride-4 convolution and a 1x1 projection to the stride-4 blocks' width in
    place of the stem and those blocks; the stride-8 blocks and the output are the same."""
    cfgs = truncated_blocks(backbone_spec(name))
    assert stride4_split(cfgs) == first and cfgs[first - 1].out_channels == c4 and cfgs[first].stride == 2
    ref = build_truncated(name, in_channels=1)
    net = build_truncated(name, in_channels=1, stem="s4", stem_channels=40).eval()
    assert isinstance(net[0], Stride4Stem) and net.first_block == first and len(net) == len(ref) - first
    conv = net[0][0]
    assert (conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride) == (1, 40, (6, 6), (4, 4))
    assert net[0][3].out_channels == c4
    for a, b in zip(list(net)[1:], list(ref)[first + 1:]):
        assert a.cfg == b.cfg
    with torch.no_grad():
        assert net[0](torch.rand(1, 1, 64, 72)).shape == (1, c4, 16, 18)
        assert net(torch.rand(2, 1, 64, 72)).shape == (2, net.out_channels, 8, 9)
    dw = build_truncated(name, in_channels=1, stem="s4dw", stem_channels=40).eval()  # the 3x3 factored
    assert [type(m).__name__ for m in dw[0]][3:] == ["Conv2d", "BatchNorm2d", "Hardswish", "Conv2d", "BatchNorm2d"]
    assert dw[0][3].groups == 40 and dw[0][3].kernel_size == (3, 3) and dw[0][6].kernel_size == (1, 1)
    assert dw[0][6].out_channels == c4 and dw.first_block == first
    assert sum(p.numel() for p in dw[0].parameters()) < sum(p.numel() for p in net[0].parameters()) / 3
    with torch.no_grad():
        assert dw(torch.rand(2, 1, 64, 72)).shape == (2, net.out_channels, 8, 9)
    with pytest.raises(ValueError, match="unknown stem"):
        build_truncated(name, stem="s2")


def test_truncation_rejects_unreachable_stride() -> None:
    with pytest.raises(ValueError, match="stride 12"):
        truncated_blocks(backbone_spec("mn2"), stride=12)


def test_girb_skip_connection_only_when_shapes_match() -> None:
    torch.manual_seed(0)
    x = torch.rand(1, 16, 8, 8)
    for cfg, residual in [(GIRBConfig(16, 96, 16, 3, 1), True), (GIRBConfig(16, 96, 24, 3, 1), False),
                          (GIRBConfig(16, 96, 16, 3, 2), False)]:
        block = GIRB(cfg).eval()
        assert block.residual is residual
        torch.nn.init.zeros_(block.project[1].weight)  # projection output 0 -> block = skip path only
        with torch.no_grad():
            y = block(x)
        if residual:
            assert torch.equal(y, x)
        else:
            assert y.shape[1] == cfg.out_channels and y.shape[-1] == 8 // cfg.stride
            assert torch.count_nonzero(y) == 0


def test_girb_parts() -> None:
    no_exp = GIRB(GIRBConfig(32, 32, 16, 3, 1, "relu6"))
    assert isinstance(no_exp.expand, torch.nn.Identity)  # expansion factor 1: no 1x1 expansion conv
    se = GIRB(GIRBConfig(24, 72, 40, 5, 2, "relu", se_channels=24))
    assert isinstance(se.se, SqueezeExcitation) and se.depthwise[0].groups == 72
    assert se.depthwise[0].kernel_size == (5, 5) and se.depthwise[0].stride == (2, 2)
    with pytest.raises(ValueError, match="stride"):
        GIRBConfig(8, 8, 8, stride=3)
    with pytest.raises(ValueError, match="activation"):
        GIRBConfig(8, 8, 8, activation="gelu")


def test_make_divisible() -> None:
    assert [make_divisible(v) for v in (18, 30, 120, 168, 240, 3)] == [24, 32, 120, 168, 240, 8]


def test_softplus_score_eq1() -> None:
    x = torch.linspace(-30, 30, 601, dtype=torch.float64)
    sp = torch.log1p(torch.exp(x))
    torch.testing.assert_close(softplus_score(x), sp / (sp + 1), rtol=0, atol=1e-10)
    assert math.isclose(float(softplus_score(torch.tensor(0.0))), math.log(2) / (math.log(2) + 1), rel_tol=1e-6)
    extreme = softplus_score(torch.tensor([-float("inf"), -1e4, 1e4, float("inf")]))
    assert torch.isfinite(extreme).all() and extreme[0] == 0 and extreme[-1] == 1
    assert ((extreme >= 0) & (extreme <= 1)).all()
    y = softplus_score(torch.linspace(-50, 50, 1001))
    assert (y[1:] >= y[:-1]).all()
    g = torch.linspace(-50, 50, 101, requires_grad=True)
    softplus_score(g).sum().backward()
    assert torch.isfinite(g.grad).all()
