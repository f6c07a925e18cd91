"""Checkpoint I/O: round trip, shipped names, and refusal of every kind of bad file without running it."""
from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from astrofeat.models import build, load, load_checkpoint, load_r2d2_original, registry, save_checkpoint
from astrofeat.models.blocks import softplus_score

torch.set_num_threads(2)


def _outputs_equal(a: torch.nn.Module, b: torch.nn.Module, size=(64, 72)) -> None:
    x = torch.rand(1, 1, *size)
    with torch.no_grad():
        oa, ob = a.eval()(x), b.eval()(x)
    for k in oa:
        assert torch.equal(oa[k], ob[k]), k


def _randomise_bn_statistics(model: torch.nn.Module) -> None:
    g = torch.Generator().manual_seed(3)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)


@pytest.fixture()
def saved(tmp_path: Path) -> tuple[torch.nn.Module, Path]:
    torch.manual_seed(0)
    model = build("lafe-en0", overrides=["desc_se=true"])
    _randomise_bn_statistics(model)
    path = save_checkpoint(model, tmp_path / "ckpt", {"training": {"lr": 1e-3}, "data": ["eros-train"],
                                                      "steps": 12, "metrics": {"val_loss": -0.9}})
    return model, path


def test_round_trip(saved) -> None:
    model, path = saved
    assert sorted(p.name for p in path.iterdir()) == ["model.json", "model.safetensors"]
    meta = json.loads((path / "model.json").read_text())
    assert meta["format"] == "astrofeat-checkpoint" and meta["format_version"] == 1
    assert meta["architecture"] == "lafe-en0" and meta["config"]["desc_se"] is True
    assert meta["steps"] == 12 and meta["metrics"] == {"val_loss": -0.9} and meta["data"] == ["eros-train"]
    assert meta["training"] == {"lr": 1e-3} and len(meta["weights_sha256"]) == 64
    for target in (path / "model.json", path / "model.safetensors", str(path)):
        loaded = load(target)
        assert not loaded.training and loaded.arch_name == "lafe-en0" and loaded.config.desc_se
    _outputs_equal(model, loaded)
    assert load_checkpoint(path).checkpoint_meta["steps"] == 12


def test_save_rejects_unknown_meta(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown meta keys"):
        save_checkpoint(build("lafe"), tmp_path / "c", {"epochs": 3})


def test_shipped_names(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(registry, "SHIPPED_DIR", tmp_path / "weights")
    with pytest.raises(FileNotFoundError, match="no shipped weights for 'lafe' yet"):
        load("lafe")
    with pytest.raises(FileNotFoundError, match="load_r2d2_original"):
        load("r2d2-orig")
    model = build("lafe")
    save_checkpoint(model, tmp_path / "weights" / "lafe")
    _outputs_equal(model, load("lafe"))
    with pytest.raises(FileNotFoundError, match="neither a network name"):
        load("lafe-xl")


def _edit_meta(path: Path, **changes) -> None:
    meta = json.loads((path / "model.json").read_text())
    meta.update(changes)
    (path / "model.json").write_text(json.dumps(meta))


def test_wrong_architecture(saved) -> None:
    _, path = saved
    _edit_meta(path, architecture="superpoint")
    with pytest.raises(ValueError, match="unknown architecture 'superpoint'"):
        load(path)
    _edit_meta(path, architecture="lafe-sm", config={"backbone": "mn2", "desc_se": False})
    with pytest.raises(ValueError, match="tensors do not fit lafe-sm"):
        load(path)


def test_bad_config_and_format(saved) -> None:
    _, path = saved
    _edit_meta(path, config={"backbone": "en0", "width_mult": 2})
    with pytest.raises(ValueError, match="config does not fit lafe-en0"):
        load(path)
    _edit_meta(path, format_version=7)
    with pytest.raises(ValueError, match="format_version 7"):
        load(path)
    (path / "model.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load(path)


def test_truncated_weights(saved) -> None:
    _, path = saved
    weights = path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(ValueError, match="truncated or altered"):
        load(path)
    _edit_meta(path, weights_sha256=None)  # without the hash, safetensors itself refuses the file
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        load(path)


def test_shape_mismatch(saved) -> None:
    model, path = saved
    state = {k: v.clone() for k, v in model.state_dict().items()}
    state["detector.weight"] = torch.zeros(64, 72, 3, 3)
    save_file(state, str(path / "model.safetensors"))
    _edit_meta(path, weights_sha256=None)
    with pytest.raises(ValueError, match=r"detector.weight has shape \(64, 72, 3, 3\)"):
        load(path)


class _Payload:
    """Unpickling this creates the marker file: proof that a loader ran code from the file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_pickled_code_is_never_executed(saved, tmp_path: Path) -> None:
    _, path = saved
    marker = tmp_path / "EXECUTED"
    payload = pickle.dumps({"state_dict": _Payload(marker)})
    pickle.loads(payload)  # the payload is live: plain unpickling runs it
    assert marker.exists()
    marker.unlink()

    (path / "model.safetensors").write_bytes(payload)  # a pickle where the weights should be
    _edit_meta(path, weights_sha256=None)
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        load(path)
    pt = tmp_path / "model.pt"
    pt.write_bytes(payload)
    with pytest.raises(ValueError, match="not an astrofeat checkpoint"):
        load(pt)
    torch.save({"net": "Quad_L2Net_ConfCFS()", "state_dict": _Payload(marker)}, tmp_path / "evil_r2d2.pt")
    with pytest.raises(ValueError, match="not a tensors-only R2D2 weights file"):
        load_r2d2_original(tmp_path / "evil_r2d2.pt")
    assert not marker.exists()


# --- original R2D2 files -------------------------------------------------------------------------

class _OriginalR2D2(torch.nn.Module):
    """The original R2D2 (Quad_L2Net_ConfCFS) module layout, written independently of astrofeat's
    classes, to produce a state dict in that file format and a reference forward pass."""

    def __init__(self, sal_channels: int = 1) -> None:
        super().__init__()
        ops, c, dil = [], 3, 1
        # (out, kernel, stride-that-becomes-dilation, bn, relu)
        for out, k, stride, bn, relu in [(32, 3, 1, 1, 1), (32, 3, 1, 1, 1), (64, 3, 2, 1, 1), (64, 3, 1, 1, 1),
                                         (128, 3, 2, 1, 1), (128, 3, 1, 1, 1), (128, 2, 2, 1, 0),
                                         (128, 2, 2, 1, 0), (128, 2, 2, 0, 0)]:
            ops.append(torch.nn.Conv2d(c, out, k, padding=((k - 1) * dil) // 2, dilation=dil))
            dil *= stride
            if bn:
                ops.append(torch.nn.BatchNorm2d(out, affine=False))
            if relu:
                ops.append(torch.nn.ReLU())
            c = out
        self.ops = torch.nn.ModuleList(ops)
        self.clf = torch.nn.Conv2d(128, 2, 1)
        self.sal = torch.nn.Conv2d(128, sal_channels, 1)

    def forward(self, rgb: torch.Tensor) -> dict:
        x = (rgb - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)) / torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
        for op in self.ops:
            x = op(x)
        rel, rep = self.clf(x ** 2), self.sal(x ** 2)
        rep = softplus_score(rep) if rep.shape[1] == 1 else torch.softmax(rep, 1)[:, 1:2]
        return {"des": F.normalize(x, dim=1), "det": rep, "qlt": torch.softmax(rel, 1)[:, 1:2]}


@pytest.mark.parametrize("sal_channels", [1, 2])
def test_load_r2d2_original(tmp_path: Path, sal_channels: int) -> None:
    torch.manual_seed(0)
    ref = _OriginalR2D2(sal_channels)
    _randomise_bn_statistics(ref)
    state = {"module." + k: v for k, v in ref.state_dict().items() if not k.endswith("num_batches_tracked")}
    torch.save({"net": "Quad_L2Net_ConfCFS()", "state_dict": state}, tmp_path / "r2d2_WASF_N16.pt")
    model = load_r2d2_original(tmp_path / "r2d2_WASF_N16.pt")
    assert model.arch_name == "r2d2-orig" and model.config.rgb_input
    assert model.config.repeatability_channels == sal_channels and model.config.reliability_channels == 2
    gray = torch.rand(1, 1, 64, 72)
    with torch.no_grad():
        expected, got = ref.eval()(gray.expand(-1, 3, -1, -1)), model(gray)
    for k in ("des", "det", "qlt"):
        torch.testing.assert_close(got[k], expected[k], rtol=0, atol=1e-5)
    # an R2D2-Orig model saves and loads as an ordinary checkpoint
    _outputs_equal(model, load(save_checkpoint(model, tmp_path / "r2d2-orig")))


def test_load_r2d2_original_rejects_other_layouts(tmp_path: Path) -> None:
    torch.save({"net": "Fast_Quad_L2Net_ConfCFS()", "state_dict": {"module.ops.0.weight": torch.zeros(32, 3, 3, 3)}},
               tmp_path / "fast.pt")
    with pytest.raises(ValueError, match="not the R2D2 \\(Quad_L2Net\\) layout"):
        load_r2d2_original(tmp_path / "fast.pt")
    with pytest.raises(FileNotFoundError):
        load_r2d2_original(tmp_path / "missing.pt")
