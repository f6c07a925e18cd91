"""Each network exports to ONNX with dynamic batch, H and W, and ONNX Runtime agrees with torch."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from astrofeat.deploy import onnx_export
from astrofeat.deploy.onnx_export import export_onnx
from astrofeat.extract.onnx_graph import OUTPUT_NAMES
from astrofeat.models import build

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
torch.set_num_threads(2)

# every distinct network graph: the two U-Net heads, R2D2-VGG gray / RGB with softmax head, and the
# three LAFE backbones (lafe = lafe-mn3 without descriptor SE, lafe-sm = lafe-mn2; SE covered on mn3),
# and LAFE with the stride-4 stem
CASES = {"hafe-r2d2": [], "r2d2-orig": [], "lafe-mn3": ["desc_se=true"], "lafe": ["stem=s4"],
         "hafe-disk": [], "r2d2-vgg": [], "lafe-mn2": [], "lafe-en0": []}
# torch.export with symbolic shapes costs 5-25 s of CPU per network (the TorchScript exporter < 2 s):
# the default run exports one graph of each family with torch.export, `-m slow` the others
SLOW_DYNAMO = {"hafe-disk", "r2d2-vgg", "lafe-mn2", "lafe-en0", "lafe"}
CHECKS = [(1, 64, 72), (3, 72, 80)]  # batch and sizes other than the batch-2 64x64 export example;
# 72 is not a multiple of 16, so the U-Net's internal padding runs with symbolic sizes


def _model(name: str) -> torch.nn.Module:
    torch.manual_seed(0)
    model = build(name, overrides=CASES[name]).eval()
    for m in model.modules():  # non-trivial BatchNorm statistics, so folding errors would show
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    return model


def _session(path: Path):
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def _check_against_torch(model: torch.nn.Module, session, name: str) -> None:
    assert [o.name for o in session.get_outputs()] == list(OUTPUT_NAMES)
    dims = session.get_inputs()[0].shape
    assert all(isinstance(d, str) for d in (dims[0], dims[2], dims[3])) and dims[1] == 1  # symbolic B, H, W
    g = torch.Generator().manual_seed(5)
    for b, h, w in CHECKS:
        x = torch.rand(b, 1, h, w, generator=g)
        with torch.no_grad():
            ref = model(x)
        got = dict(zip(OUTPUT_NAMES, session.run(None, {"image": x.numpy()})))
        for k in OUTPUT_NAMES:
            assert got[k].shape == tuple(ref[k].shape), (k, b, h, w)
            np.testing.assert_allclose(got[k], ref[k].numpy(), rtol=0, atol=1e-4, err_msg=f"{name} {k} {b}x{h}x{w}")


@pytest.fixture(scope="module")
def dynamo_exported(tmp_path_factory: pytest.TempPathFactory):
    cache: dict[str, tuple] = {}

    def get(name: str):
        if name not in cache:
            model = _model(name)
            path = tmp_path_factory.mktemp("onnx") / f"{name}.onnx"
            assert export_onnx(model, path, exporter="dynamo") == "dynamo"
            cache[name] = (model, path, _session(path))
        return cache[name]

    return get


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW_DYNAMO else n
                                  for n in CASES])
def test_dynamo_export_matches_torch(dynamo_exported, name: str) -> None:
    model, _, session = dynamo_exported(name)
    _check_against_torch(model, session, name)


@pytest.mark.parametrize("name", list(CASES))
def test_torchscript_fallback_matches_torch(tmp_path: Path, name: str) -> None:
    model = _model(name)
    assert export_onnx(model, tmp_path / "m.onnx", exporter="torchscript") == "torchscript"
    _check_against_torch(model, _session(tmp_path / "m.onnx"), name)


def test_lafe_graph_has_no_resize(dynamo_exported) -> None:
    _, path, session = dynamo_exported("lafe-mn3")
    ops = {n.op_type for n in onnx.load(str(path)).graph.node}
    assert "Resize" not in ops and "Upsample" not in ops
    des = session.run(["des"], {"image": np.zeros((1, 1, 512, 512), np.float32)})[0]
    assert des.shape == (1, 128, 64, 64)


def test_auto_falls_back_and_says_so(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                     caplog: pytest.LogCaptureFixture) -> None:
    def broken(*args, **kwargs):
        raise RuntimeError("simulated torch.export failure")

    monkeypatch.setattr(onnx_export, "_export_dynamo", broken)
    model = build("lafe").train()
    with caplog.at_level(logging.WARNING, logger=onnx_export.__name__):
        assert export_onnx(model, tmp_path / "m.onnx") == "torchscript"
    assert "simulated torch.export failure" in caplog.text and "TorchScript" in caplog.text
    assert model.training  # the caller's model is left as it was
    with pytest.raises(RuntimeError, match="simulated"):
        export_onnx(model, tmp_path / "n.onnx", exporter="dynamo")


def test_export_rejects_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="multiples of 16"):
        export_onnx(build("lafe"), tmp_path / "x.onnx", example_size=(72, 64))
    with pytest.raises(ValueError, match="min_size 32"):
        export_onnx(build("hafe-disk"), tmp_path / "x.onnx", example_size=(16, 16))
    with pytest.raises(ValueError, match="exporter"):
        export_onnx(build("lafe"), tmp_path / "x.onnx", exporter="tflite")
