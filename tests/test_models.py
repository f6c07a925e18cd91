"""Every network meets the dense output contract (DESIGN.md); architecture details of each."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from astrofeat.config import ConfigError
from astrofeat.models import ARCHITECTURES, build, make_config
from astrofeat.models.blocks import SqueezeExcitation, softplus_score
from astrofeat.models.profile import count_macs, count_parameters
from astrofeat.models.r2d2 import ScoreHead
from astrofeat.models.unet import UNet

torch.set_num_threads(2)

NAMES = sorted(ARCHITECTURES)
SIZES = [(64, 72), (72, 80)]  # 72 = 9 * 8: an odd multiple of 8 (not of 16); 80 and 64: even


@pytest.fixture(scope="module")
def models() -> dict:
    torch.manual_seed(0)
    return {n: build(n).eval() for n in NAMES}


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("size", SIZES)
def test_output_contract(models: dict, name: str, size: tuple[int, int]) -> None:
    model = models[name]
    h, w = size
    s = model.stride
    x = torch.rand(2, 1, h, w, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        out = model(x)
        again = model(x)
        alone = model(x[1:])
    assert set(out) == {"des", "det", "qlt"}
    assert out["des"].shape == (2, model.descriptor_dim, h // s, w // s)
    assert out["det"].shape == out["qlt"].shape == (2, 1, h, w)
    for k in ("det", "qlt"):
        assert torch.isfinite(out[k]).all() and out[k].min() >= 0 and out[k].max() <= 1
    torch.testing.assert_close(out["des"].norm(dim=1), torch.ones(2, h // s, w // s), rtol=0, atol=1e-5)
    for k in out:  # deterministic, and no image influences another in the batch
        assert torch.equal(out[k], again[k])
        torch.testing.assert_close(out[k][1:], alone[k], rtol=0, atol=1e-5)
    if name in ("hafe-disk", "lafe", "lafe-sm", "lafe-mn2", "lafe-mn3", "lafe-en0"):
        assert torch.equal(out["qlt"], torch.ones_like(out["qlt"]))  # no reliability head
    else:
        assert not torch.equal(out["qlt"], torch.ones_like(out["qlt"]))


@pytest.mark.parametrize("name", NAMES)
def test_bad_sizes_raise(models: dict, name: str) -> None:
    model = models[name]
    for shape in [(1, 1, 60, 64), (1, 1, 64, 68), (1, 1, 7, 8)]:
        with pytest.raises(ValueError, match="multiples of 8"):
            model(torch.rand(*shape))
    with pytest.raises(ValueError, match=r"grayscale batch \(B, 1, H, W\)"):
        model(torch.rand(1, 3, 64, 64))
    with pytest.raises(ValueError, match="grayscale batch"):
        model(torch.rand(64, 64))


def test_smallest_sizes(models: dict) -> None:
    with pytest.raises(ValueError, match="at least 32x32"):  # instance norm needs a 2x2 deepest map
        models["hafe-disk"](torch.rand(1, 1, 16, 64))
    with torch.no_grad():
        assert models["hafe-r2d2"](torch.rand(1, 1, 32, 40))["det"].shape == (1, 1, 32, 40)
        assert models["lafe"](torch.rand(1, 1, 8, 8))["des"].shape == (1, 128, 1, 1)
        assert models["r2d2-vgg"](torch.rand(1, 1, 8, 8))["det"].shape == (1, 1, 8, 8)


@pytest.mark.parametrize("name", ["hafe-r2d2", "hafe-disk", "r2d2-vgg", "lafe"])
def test_raw_outputs_for_losses(models: dict, name: str) -> None:
    model = models[name]
    x = torch.rand(1, 1, 64, 80)
    with torch.no_grad():
        out, raw = model(x), model(x, raw=True)
    torch.testing.assert_close(F.normalize(raw["des_raw"], dim=1), out["des"])
    torch.testing.assert_close(softplus_score(raw["det_logits"]), out["det"])
    assert ("qlt_logits" in raw) == name.startswith(("hafe-r2d2", "r2d2"))
    if "qlt_logits" in raw:
        torch.testing.assert_close(softplus_score(raw["qlt_logits"]), out["qlt"])


def test_declared_strides(models: dict) -> None:
    for name, model in models.items():
        assert model.stride == (8 if name.startswith("lafe") else 1)
        assert model.size_multiple == 8 and model.descriptor_dim == 128 and model.arch_name == name
    assert models["hafe-r2d2"].native_multiple == 16 and models["lafe"].native_multiple == 8


def test_unet_is_disks() -> None:
    # DISK's U-Net on RGB with the 129-channel last layer: 9 convs 5x5 (widths 3-16-32-64-64-64, up
    # 64+64 -> 64, 64+64 -> 64, 64+32 -> 64, 64+16 -> 129) + per-channel PReLU before all but the first
    unet = UNet(in_channels=3, out_channels=129)
    assert count_parameters(unet) == 1_092_369
    assert sum(isinstance(m, torch.nn.InstanceNorm2d) for m in unet.modules()) == 8
    assert sum(isinstance(m, torch.nn.PReLU) for m in unet.modules()) == 8
    assert all(m.kernel_size == (5, 5) for m in unet.modules() if isinstance(m, torch.nn.Conv2d))
    with pytest.raises(ValueError, match="len\\(up\\)"):
        UNet(down=[16, 32, 64], up=[64, 64])


def test_unet_pads_by_edge_replication_and_crops_back() -> None:
    torch.manual_seed(0)
    unet = UNet(out_channels=4).eval()
    x = torch.rand(1, 1, 72, 80)
    with torch.no_grad():
        y = unet(x)
        # the same image edge-padded to 80x80 by hand gives the same crop: padding is replicate + crop
        y_pad = unet(F.pad(x, (0, 0, 0, 8), mode="replicate"))
    assert y.shape == (1, 4, 72, 80)
    torch.testing.assert_close(y, y_pad[:, :, :72], rtol=0, atol=1e-5)


def test_r2d2_heads_fed_squared_descriptors(models: dict) -> None:
    model = models["hafe-r2d2"]
    x = torch.rand(1, 1, 64, 64)
    with torch.no_grad():
        d = model.descriptor(model.unet(x))
        rep = softplus_score(model.repeatability.conv(d * d))
        assert model.descriptor.kernel_size == (1, 1)
        torch.testing.assert_close(rep, model(x)["det"])


def test_r2d2_vgg_original_layout(models: dict) -> None:
    # the original R2D2 (RGB input, 1-channel repeatability, 2-channel reliability): 3x3 convs
    # 3-32-32-64-64-128-128 and three 2x2 convs 128-128-128-128, each with bias; BN without affine
    orig = models["r2d2-orig"]
    assert count_parameters(orig) == 484_387
    convs = [m for m in orig.layers.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.dilation[0] for c in convs] == [1, 1, 1, 2, 2, 4, 4, 8, 16]
    assert [c.kernel_size[0] for c in convs] == [3] * 6 + [2] * 3
    assert all(c.stride == (1, 1) for c in convs)  # full resolution throughout
    assert count_parameters(models["r2d2-vgg"]) == 484_387 - 2 * 32 * 9 - 129  # gray input, 1-channel heads


def test_two_channel_head_is_softmax() -> None:
    head = ScoreHead(8, channels=2)
    x = torch.rand(2, 8, 4, 4)
    _, score = head(x)
    torch.testing.assert_close(score, torch.softmax(head.conv(x), dim=1)[:, 1:2])


def test_disk_splits_last_layer(models: dict) -> None:
    model = models["hafe-disk"]
    assert model.unet.out_channels == 129
    x = torch.rand(1, 1, 64, 64)
    with torch.no_grad():
        y = model.unet(x)
        out = model(x)
    torch.testing.assert_close(out["des"], F.normalize(y[:, :128], dim=1))
    torch.testing.assert_close(out["det"], softplus_score(y[:, 128:]))


def test_lafe_heads(models: dict) -> None:
    lafe, sm = models["lafe"], models["lafe-sm"]
    assert lafe.config.backbone == "mn3" and not lafe.config.desc_se
    assert sm.config.backbone == "mn2" and not sm.config.desc_se
    assert lafe.detector.out_channels == 64 and lafe.detector.kernel_size == (1, 1)  # 8x8 cell, no dustbin
    girb = lafe.descriptor[0]
    assert girb.cfg.out_channels == 128 and girb.cfg.expanded_channels == 6 * 72
    assert isinstance(girb.se, torch.nn.Identity)
    se = build("lafe", overrides=["desc_se=true"])
    assert isinstance(se.descriptor[0].se, SqueezeExcitation)
    assert build("lafe-sm").backbone.out_channels == 64 and build("lafe-en0").backbone.out_channels == 72


def test_lafe_never_upsamples_descriptors(monkeypatch: pytest.MonkeyPatch) -> None:
    model = build("lafe").eval()

    def forbidden(*args, **kwargs):
        raise AssertionError("LAFE interpolated a map")

    monkeypatch.setattr(F, "interpolate", forbidden)
    monkeypatch.setattr(torch.nn.Upsample, "forward", forbidden)
    with torch.no_grad():
        out = model(torch.rand(1, 1, 512, 512))
    assert out["des"].shape == (1, 128, 64, 64) and out["det"].shape == (1, 1, 512, 512)


def test_pixel_shuffle_cell_layout() -> None:
    model = build("lafe").eval()
    x = torch.rand(1, 1, 16, 16)
    with torch.no_grad():
        cells = softplus_score(model.detector(model.backbone(x)))  # (1, 64, 2, 2): one 8x8 cell each
        det = model(x)["det"]
    # channel c of cell (i, j) scores pixel (8 i + c // 8, 8 j + c % 8)
    torch.testing.assert_close(det[0, 0, 8 + 3, 5], cells[0, 3 * 8 + 5, 1, 0])
    torch.testing.assert_close(det[0, 0, 7, 15], cells[0, 63, 0, 1])


def test_registry_configs() -> None:
    with pytest.raises(ConfigError):
        build("lafe", {"desc_sse": True})
    with pytest.raises(ConfigError):
        build("hafe-disk", overrides=["kernel=3"])
    with pytest.raises(ValueError, match="unknown network"):
        build("superpoint")
    with pytest.raises(ValueError, match="backbone"):
        build("lafe", {"backbone": "mn4"})
    assert make_config("lafe-en0", {"desc_se": True}).backbone == "en0"
    assert build("hafe-r2d2", {"down": [8, 16, 16, 16, 16], "up": [16, 16, 16]}).unet.down[0][2].in_channels == 8


def test_macs_counted() -> None:
    # a single 3x3 conv 1 -> 8 on 16x16: 16 * 16 * 8 * 9 MACs; the Linear 8 -> 2: 16
    net = torch.nn.Sequential(torch.nn.Conv2d(1, 8, 3, padding=1), torch.nn.AdaptiveAvgPool2d(1),
                              torch.nn.Flatten(), torch.nn.Linear(8, 2))
    assert count_macs(net, 16, 16) == 16 * 16 * 8 * 9 + 16
    assert 0.5e9 < count_macs(build("lafe")) < 2e9


def trained_stride8_lafe():
    """The shipped LAFE's trained weights without its stride-4 decoder (``fine``), if it has one: a stride-8 LAFE
    whose descriptors are not nearly constant, as a random network's are."""
    from dataclasses import replace

    from astrofeat.models.registry import build, load

    shipped = load("lafe").eval()
    if not shipped.config.fine:
        return shipped
    net = build("lafe", replace(shipped.config, fine=False)).eval()
    unexpected = net.load_state_dict(shipped.state_dict(), strict=False).unexpected_keys
    assert unexpected and all(k.startswith("fine.") for k in unexpected)
    return net


def test_lafe_descriptor_context_starts_switched_off():
    """desc_context: a LAFE without it starts it unchanged (only context.* missing, LAFE.new_modules); once its
    BN scale is non-zero it changes the descriptors, not the detections, at odd stride-8 sizes too."""
    from dataclasses import replace

    from astrofeat.models.registry import build

    torch.manual_seed(0)
    base = trained_stride8_lafe()
    net = build("lafe", replace(base.config, desc_context=True)).eval()
    missing = net.load_state_dict(base.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("context.") for k in missing) and net.new_modules() == ("context.",)
    x = torch.rand(1, 1, 200, 136)  # stride-8 map 25 x 17: the stride-16 context is upsampled back to it
    with torch.no_grad():
        assert torch.equal(net(x)["des"], base(x)["des"])
        torch.nn.init.normal_(net.context[1][1].weight, 0.0, 1.0)
        a, b = net(x), base(x)
    assert a["des"].shape == b["des"].shape == (1, 128, 25, 17) and torch.equal(a["det"], b["det"])
    assert (a["des"] - b["des"]).abs().max() > 1e-2


def test_lafe_fine_decoder_starts_as_the_upsampled_stride8_lafe() -> None:
    """fine=True: a trained stride-8 LAFE starts it (only fine.* missing, LAFE.new_modules) with the same
    detections and its descriptors read through a 2x bilinear upsampling; the map is then at stride 4 and the
    zero-initialised convs, once set, change both the descriptors and the places in the 4x4 cells."""
    from dataclasses import replace

    from astrofeat.models.registry import build

    torch.manual_seed(0)
    base = trained_stride8_lafe()
    net = build("lafe", replace(base.config, fine=True)).eval()
    missing = net.load_state_dict(base.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("fine.") for k in missing) and net.new_modules() == ("fine.",)
    assert net.stride == 4 and base.stride == 8 and net.cell == 8
    x = torch.rand(1, 1, 64, 96)
    with torch.no_grad():
        a, b = net(x), base(x)
        assert a["des"].shape == (1, 128, 16, 24) and torch.equal(a["det"], b["det"])
        up = torch.nn.functional.interpolate(base(x, raw=True)["des_raw"], size=(16, 24), mode="bilinear",
                                             align_corners=False)
        assert torch.allclose(a["des"], torch.nn.functional.normalize(up, dim=1), atol=1e-5)
        net.fine.place.bias.copy_(torch.arange(16.0))  # offset k on pixel (k // 4, k % 4) of every 4x4 cell
        torch.nn.init.normal_(net.fine.descriptor.weight, 0.0, 1.0)
        c = net(x, raw=True)
        diff = c["det_logits"] - base(x, raw=True)["det_logits"]
    assert torch.allclose(diff[0, 0, 4:8, 8:12], torch.arange(16.0).view(4, 4))
    assert (torch.nn.functional.normalize(c["des_raw"], dim=1) - a["des"]).abs().max() > 1e-2
    with pytest.raises(ValueError, match="stride-4 stem"):
        build("lafe", overrides=["fine=true"])


def test_lafe_input_norm_makes_the_network_invariant_to_an_exposure_gain() -> None:
    """input_norm=lit_mean: each image scaled by level / (mean of its pixels above the floor), so a gain that moves
    no pixel across the floor leaves every output unchanged; an image with no lit pixel passes as it is; the
    weights are those of the LAFE without it."""
    from dataclasses import replace

    from astrofeat.models.lafe import lit_mean_scale
    from astrofeat.models.registry import build

    torch.manual_seed(0)
    x = torch.rand(2, 1, 64, 96) * 0.5 + 0.1
    x[1, :, :20] = 0.0  # a dark sky band: left out of the mean
    y = lit_mean_scale(x, 0.5, 0.05)
    lit = x[1][x[1] > 0.05]
    assert torch.allclose(y[1], x[1] * (0.5 / lit.mean()), rtol=1e-5)
    assert torch.allclose(y[0][x[0] > 0.05].mean(), torch.tensor(0.5), rtol=1e-5)
    dark = torch.full((1, 1, 8, 8), 0.01)
    assert torch.equal(lit_mean_scale(dark, 0.5, 0.05), dark)
    from astrofeat.models.registry import load

    shipped = load("lafe").eval()  # trained weights: a random network's outputs are nearly constant
    base = build("lafe", replace(shipped.config, input_norm="none")).eval()
    net = build("lafe", replace(shipped.config, input_norm="lit_mean")).eval()
    base.load_state_dict(shipped.state_dict())
    net.load_state_dict(shipped.state_dict())
    with torch.no_grad():
        a, b = net(x), net(x * 0.6)  # 0.6 * [0.1, 0.6] stays above the floor
        c = base(x * 0.6)
    for k in ("des", "det"):
        assert torch.allclose(a[k], b[k], atol=1e-5), k
        d = base(x)
    assert float((d["des"] - c["des"]).abs().max()) > 1e-3  # without it the gain changes the outputs
    with pytest.raises(ValueError, match="input_norm"):
        build("lafe", overrides=["input_norm=percentile"])
    with pytest.raises(ValueError, match="input_norm_level"):
        build("lafe", overrides=["input_norm=lit_mean", "input_norm_level=0"])


def test_lafe_desc_blur_smooths_the_stride8_map_only() -> None:
    """desc_blur=b: the raw stride-8 descriptor map filtered by [b, 1-2b, b] per axis (a constant map kept,
    edges replicated); detections and the weights are those of the unblurred LAFE."""
    from dataclasses import replace

    from astrofeat.models.lafe import blur3, blur_kernel
    from astrofeat.models.registry import build

    torch.manual_seed(0)
    x = torch.rand(2, 3, 5, 7)
    kernel = blur_kernel(0.125, 3)
    assert torch.allclose(blur3(torch.ones_like(x), kernel), torch.ones_like(x))
    y = blur3(x, kernel)
    want = 0.125 * x[:, :, 1, 2] + 0.75 * x[:, :, 2, 2] + 0.125 * x[:, :, 3, 2]  # along rows, at an inner cell
    want = (0.125 * (0.125 * x[:, :, 1, 1] + 0.75 * x[:, :, 2, 1] + 0.125 * x[:, :, 3, 1]) + 0.75 * want
            + 0.125 * (0.125 * x[:, :, 1, 3] + 0.75 * x[:, :, 2, 3] + 0.125 * x[:, :, 3, 3]))
    assert torch.allclose(y[:, :, 2, 2], want, atol=1e-6)
    base = build("lafe").eval()
    net = build("lafe", replace(base.config, desc_blur=0.125)).eval()
    net.load_state_dict(base.state_dict())
    img = torch.rand(1, 1, 64, 96)
    with torch.no_grad():
        a, b = net(img, raw=True), base(img, raw=True)
    assert torch.equal(a["det"], b["det"]) and torch.allclose(a["des_raw"], blur3(b["des_raw"], blur_kernel(0.125, 128)),
                                                     atol=1e-6)
    with pytest.raises(ValueError, match="desc_blur"):
        build("lafe", overrides=["desc_blur=0.5"])


def test_lafe_s4place_starts_as_the_conv_head_and_needs_a_stride4_stem():
    """det_head='s4place': a zero-initialised 1x1 conv of the stride-4 stem's map adds a logit offset per pixel
    of its 4x4 cell; a conv-head LAFE's weights start it unchanged (only place4.* missing, LAFE.new_modules)."""
    from dataclasses import replace

    from astrofeat.models.registry import build

    torch.manual_seed(0)
    base = build("lafe", overrides=["stem=s4dw"]).eval()
    net = build("lafe", replace(base.config, det_head="s4place")).eval()
    missing = net.load_state_dict(base.state_dict(), strict=False).missing_keys
    assert sorted(missing) == ["place4.bias", "place4.weight"] and net.new_modules() == ("place4.",)
    x = torch.rand(1, 1, 64, 96)
    with torch.no_grad():
        assert torch.equal(net(x)["det"], base(x)["det"])
        net.place4.bias.copy_(torch.arange(16.0))  # offset k lands on pixel (k // 4, k % 4) of every 4x4 cell
        diff = net(x, raw=True)["det_logits"] - base(x, raw=True)["det_logits"]
    assert torch.allclose(diff[0, 0, 4:8, 8:12], torch.arange(16.0).view(4, 4))
    with pytest.raises(ValueError, match="stride-4 stem"):
        build("lafe", overrides=["det_head=s4place"])
