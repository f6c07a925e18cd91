"""Deployment: ONNX Runtime parity with torch, int8 export, `astrofeat extract` (resume after a kill,
hloc layout), the Python API and the bench's measurement machinery."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

h5py = pytest.importorskip("h5py")
ort = pytest.importorskip("onnxruntime")

from astrofeat.deploy.export import export_model, write_metadata  # noqa: E402
from astrofeat.deploy.inputs import collect_images  # noqa: E402
from astrofeat.deploy.quantize import head_convolutions  # noqa: E402
from astrofeat.extract.config import DetectConfig  # noqa: E402
from astrofeat.extract.detect import DenseExtractor, resize_image  # noqa: E402
from astrofeat.extract.feature_file import STAGING, FeatureFile  # noqa: E402
from astrofeat.extract.onnx_graph import META_PREFIX  # noqa: E402
from astrofeat.extract.onnx_runtime import OnnxExtractor  # noqa: E402
from astrofeat.features import Features  # noqa: E402
from astrofeat.io import write_png  # noqa: E402
from astrofeat.models import build, save_checkpoint  # noqa: E402

torch.set_num_threads(2)
SIZES = [(96, 128), (130, 150), (200, 184)]  # (H, W); 130 x 150 is not a multiple of 8 and gets resized
SINGLE = DetectConfig(pyramid=False, detection_threshold=0.0, density=0.004)


def _image(h: int, w: int, seed: int) -> np.ndarray:
    """A smooth random texture (H, W) float32 in [0, 1] with blob-like structure."""
    import cv2

    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.0)
    return (img - img.min()) / (img.max() - img.min() + 1e-9)


def assert_same_features(fa: Features, fb: Features, score_tol: float = 1e-6, atol: float = 1e-4) -> None:
    """The same keypoints (exact positions and scales) with descriptors and scores within ``atol``.

    Keypoints are compared as sets: scores that differ by float rounding (~1e-7) may swap the order
    of near-equal candidates, and at the budget cut-off (within ``score_tol`` of the N-th score) a
    near-tie may let a different candidate in; every other keypoint must be in both sets.
    """
    ia = {(*k, s): i for i, (k, s) in enumerate(zip(fa.keypoints.tolist(), fa.scales.tolist()))}
    pairs = [(ia[(*k, s)], j) for j, (k, s) in enumerate(zip(fb.keypoints.tolist(), fb.scales.tolist()))
             if (*k, s) in ia]
    cut = max(fa.scores.min(), fb.scores.min()) + score_tol
    common_a, common_b = {i for i, _ in pairs}, {j for _, j in pairs}
    assert all(i in common_a for i in np.nonzero(fa.scores > cut)[0])
    assert all(j in common_b for j in np.nonzero(fb.scores > cut)[0])
    assert len(pairs) >= len(fa) - 2
    i, j = np.array(pairs).T
    np.testing.assert_allclose(fa.descriptors[i], fb.descriptors[j], atol=atol, rtol=0)
    np.testing.assert_allclose(fa.scores[i], fb.scores[j], atol=atol, rtol=0)


@pytest.fixture(scope="module")
def lafe(tmp_path_factory: pytest.TempPathFactory):
    """A random LAFE (non-trivial BatchNorm statistics, scores spread over [0, 1]) as a checkpoint and
    its fp32 ONNX export (TorchScript exporter: seconds, where torch.export takes minutes on 2 cores;
    tests/test_onnx_models.py covers the torch.export graphs)."""
    root = tmp_path_factory.mktemp("deploy")
    torch.manual_seed(0)
    model = build("lafe").eval()
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    with torch.no_grad():  # spread the detection scores so that NMS ranking has no near-ties
        model.detector.weight.mul_(30.0)
    ckpt = save_checkpoint(model, root / "lafe_ckpt", {"notes": "random, for tests"})
    onnx_path = root / "lafe.onnx"
    res = export_model(ckpt, onnx_path, exporter="torchscript")
    assert res.precision == "fp32" and res.metadata["stride"] == "8"
    return {"root": root, "model": model, "ckpt": ckpt, "onnx": onnx_path}


@pytest.mark.parametrize("h, w", SIZES)
def test_onnx_runtime_matches_torch(lafe, h: int, w: int) -> None:
    img = _image(h, w, seed=h)
    tex = DenseExtractor(lafe["model"], SINGLE)
    oex = OnnxExtractor(lafe["onnx"], SINGLE, threads=1)
    assert (oex.stride, oex.size_multiple) == (tex.stride, tex.size_multiple) == (8, 8)
    lv = tex.levels(w, h)[0]
    assert (lv.width % 8, lv.height % 8) == (0, 0)
    x = resize_image(img, lv.width, lv.height)
    a, b = tex.dense_maps(x), oex.dense_maps(x)
    assert b["des"].shape == (128, lv.height // 8, lv.width // 8) and b["det"].shape == (lv.height, lv.width)
    for k in ("des", "det", "qlt"):  # the torch path keeps a leading channel axis on det / qlt
        assert float(np.abs(a[k].reshape(b[k].shape) - b[k]).max()) < 1e-4, k
    fa, fb = tex.extract(img), oex.extract(img)
    assert len(fa) == len(fb) > 10 and fa.image_size == fb.image_size == (w, h)
    assert_same_features(fa, fb)


def test_onnx_runtime_matches_torch_on_a_pyramid(lafe) -> None:
    cfg = DetectConfig(pyramid=True, min_size=64, detection_threshold=0.0)
    img = _image(160, 192, seed=3)
    fa = DenseExtractor(lafe["model"], cfg).extract(img)
    fb = OnnxExtractor(lafe["onnx"], cfg).extract(img)
    assert fb.extra["levels"] > 2 and len(np.unique(fb.scales)) > 1 and len(fa) == len(fb)
    assert_same_features(fa, fb)


def test_onnx_extractor_metadata_config_and_stride_probe(lafe, tmp_path: Path) -> None:
    import onnx

    ex = OnnxExtractor(lafe["onnx"], SINGLE)
    ops = {n.op_type for n in onnx.load(str(lafe["onnx"])).graph.node}
    assert "Softplus" not in ops and {"Exp", "Log", "Relu"} <= ops  # rewritten for ONNX Runtime's kernels
    assert ex.metadata["softplus_rewritten"] == "1" and ex.metadata["exporter"] == "torchscript"
    cfg = ex.config()
    assert cfg["precision"] == "fp32" and cfg["architecture"] == "lafe" and len(cfg["onnx_sha256"]) == 64
    assert cfg["detect"]["pyramid"] is False
    # a file without astrofeat metadata: the stride is measured by running the graph once
    bare = tmp_path / "bare.onnx"
    proto = onnx.load(str(lafe["onnx"]))
    del proto.metadata_props[:]
    onnx.save(proto, str(bare))
    plain = OnnxExtractor(bare)
    assert plain.metadata == {} and plain.stride == 8 and plain.precision == "fp32"
    write_metadata(bare, {"stride": "8"})
    assert OnnxExtractor(bare).metadata == {"stride": "8"}
    assert any(p.key == META_PREFIX + "stride" for p in onnx.load(str(bare)).metadata_props)


def test_evaluate_resolves_onnx_files(lafe, tmp_path: Path) -> None:
    from astrofeat.extract.methods import make_extractor

    ex = make_extractor(str(lafe["onnx"]), DetectConfig(pyramid=False))
    assert isinstance(ex, OnnxExtractor) and ex.name == "lafe"
    with pytest.raises(ValueError, match="not found"):
        make_extractor(str(tmp_path / "missing.onnx"))


def test_onnx_extractor_rejects_bad_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a graph")
    with pytest.raises(ValueError, match="bad.onnx"):
        OnnxExtractor(bad)
    with pytest.raises(FileNotFoundError, match="nothing.onnx"):
        OnnxExtractor(tmp_path / "nothing.onnx")


def test_int8_export_is_calibrated_and_close_to_fp32(lafe, tmp_path: Path) -> None:
    import onnx

    cal = tmp_path / "cal"
    for i in range(4):
        write_png(cal / f"c{i}.png", np.rint(_image(96, 96, seed=10 + i) * 255).astype(np.uint8))
    (cal / "broken.png").write_bytes(b"\x89PNG broken")
    out = tmp_path / "lafe-int8.onnx"
    res = export_model(lafe["onnx"], out, int8=True, calibration=cal, calibration_images=8, calibration_size=96)
    assert res.precision == "int8" and res.quantization["calibration_images"] == 4
    assert len(res.quantization["calibration_skipped"]) == 1
    graph = onnx.load(str(out)).graph
    assert {"QuantizeLinear", "DequantizeLinear"} <= {n.op_type for n in graph.node}
    heads = head_convolutions(graph)  # the head convolutions keep float weights
    inits = {i.name for i in graph.initializer}
    assert len(heads) == 2 and all(n.input[1] in inits for n in graph.node if n.name in heads)
    assert not all(n.input[1] in inits for n in graph.node if n.op_type == "Conv")
    assert res.quantization["int8_bytes"] < 0.6 * res.quantization["fp32_bytes"]
    ex = OnnxExtractor(out, SINGLE)
    assert ex.precision == "int8" and ex.config()["precision"] == "int8"
    assert res.fidelity["des_cosine"] > 0.95 and res.fidelity["det_max_abs"] < 0.05
    f = ex.extract(_image(96, 128, seed=1))
    assert len(f) > 0 and np.allclose(np.linalg.norm(f.descriptors, axis=1), 1, atol=1e-4)
    assert res.metadata["architecture"] == "lafe" and res.metadata["stride"] == "8"
    with pytest.raises(ValueError, match="--calibration"):
        export_model(lafe["ckpt"], tmp_path / "x.onnx", int8=True)
    with pytest.raises(ValueError, match="precision is int8"):
        export_model(out, tmp_path / "y.onnx", int8=True, calibration=cal)
    with pytest.raises(ValueError, match=r"\.onnx"):
        export_model(lafe["ckpt"], tmp_path / "x.bin")


def test_python_api_extracts_and_matches(lafe) -> None:
    import astrofeat

    img = _image(128, 160, seed=7)
    for model in (lafe["ckpt"], str(lafe["onnx"])):
        ex = astrofeat.extractor(model, pyramid=False, detection_threshold=0.0)
        f = ex.extract((img * 255).astype(np.uint8))
        assert len(f) == round(0.001 * 128 * 160) and f.descriptors.shape == (len(f), 128)
    assert isinstance(astrofeat.extractor(str(lafe["onnx"]), threads=1), OnnxExtractor)
    with pytest.raises(ValueError, match="unknown detection settings"):
        astrofeat.extractor(lafe["ckpt"], detection_treshold=0.1)
    # matching: a permuted, slightly perturbed copy is matched back one to one
    rng = np.random.default_rng(0)
    d = rng.normal(size=(50, 128)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    perm = rng.permutation(50)
    f1 = Features(rng.random((50, 2)) * 100, np.ones(50), np.ones(50), d, (100, 100))
    f2 = Features(f1.keypoints[perm], np.ones(50), np.ones(50), d[perm] + 0.01 * rng.normal(size=(50, 128)),
                  (100, 100))
    m = astrofeat.match(f1, f2)
    assert m.shape == (50, 2) and np.array_equal(perm[m[:, 1]], m[:, 0])
    assert len(astrofeat.match(f1, f2, ratio=0.01)) == 0


def test_collect_images_names_relative_to_each_root(tmp_path: Path) -> None:
    img = np.zeros((8, 8), np.uint8)
    for rel in ("a/x.png", "a/sub/y.png", "a/.hidden/z.png", "b/w.jpg", "b/notes.txt"):
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        write_png(p, img) if rel.endswith(".png") else p.write_bytes(b"x")
    names = [i.name for i in collect_images([tmp_path / "a"])]
    assert names == ["sub/y.png", "x.png"]
    listing = tmp_path / "list.txt"
    listing.write_text("# two images\na/x.png\n\na/sub/y.png\n")
    assert [i.name for i in collect_images([listing])] == ["a/x.png", "a/sub/y.png"]
    elsewhere = tmp_path / "lists" / "abs.txt"  # absolute entries outside the list's folder
    elsewhere.parent.mkdir()
    elsewhere.write_text(f"{tmp_path / 'a' / 'x.png'}\n{tmp_path / 'a' / 'sub' / 'y.png'}\n")
    assert [i.name for i in collect_images([elsewhere])] == ["x.png", "sub/y.png"]
    assert [i.name for i in collect_images([str(tmp_path / "a" / "**" / "*.png")])] == ["sub/y.png", "x.png"]
    assert [i.name for i in collect_images([tmp_path / "a"], root=tmp_path)] == ["a/sub/y.png", "a/x.png"]
    write_png(tmp_path / "c" / "x.png", img)
    with pytest.raises(ValueError, match="get the name 'x.png'"):
        collect_images([tmp_path / "a", tmp_path / "c"])
    with pytest.raises(ValueError, match="no such file"):
        collect_images([tmp_path / "missing"])
    with pytest.raises(ValueError, match="no image files"):
        collect_images([str(tmp_path / "b" / "*.txt")])


def test_feature_groups_are_written_as_h5py_writes_them(tmp_path: Path) -> None:
    """write_group's low-level datasets: the names, shapes, dtypes, values and layout (contiguous, no
    filters) that h5py's create_dataset gives, for a full and an empty set of features."""
    import h5py

    from astrofeat.extract.feature_file import write_group
    from astrofeat.features import Features

    rng = np.random.default_rng(3)
    full = Features(keypoints=rng.random((7, 2)) * 64, scales=np.ones(7), scores=rng.random(7),
                    descriptors=rng.random((7, 16)).astype(np.float32), image_size=(64, 48), extra={"note": "x"})
    empty = Features(keypoints=np.zeros((0, 2)), scales=np.zeros(0), scores=np.zeros(0),
                     descriptors=np.zeros((0, 16), np.float32), image_size=(64, 48))
    with h5py.File(tmp_path / "f.h5", "w") as f:
        for name, feats in (("full", full), ("empty", empty)):
            write_group(f.create_group(name), feats)
            ref = f.create_group(name + "_ref")
            ref.create_dataset("keypoints", data=feats.keypoints.astype(np.float32))
            ref.create_dataset("descriptors", data=feats.descriptors.T.astype(np.float32))
            ref.create_dataset("scores", data=feats.scores.astype(np.float32))
            ref.create_dataset("scales", data=feats.scales.astype(np.float32))
            ref.create_dataset("image_size", data=np.array(feats.image_size, np.int64))
    with h5py.File(tmp_path / "f.h5", "r") as f:
        assert f["full"].attrs["note"] == "x"
        for name in ("full", "empty"):
            g, ref = f[name], f[name + "_ref"]
            assert sorted(g) == sorted(ref) == ["descriptors", "image_size", "keypoints", "scales", "scores"]
            for k in g:
                a, b = g[k], ref[k]
                assert (a.shape, a.dtype, a.chunks, a.compression) == (b.shape, b.dtype, b.chunks, b.compression), k
                assert a.id.get_create_plist().get_layout() == b.id.get_create_plist().get_layout(), k
                np.testing.assert_array_equal(a[()], b[()])
        assert f["full/descriptors"].shape == (16, 7) and f["empty/keypoints"].shape == (0, 2)


def test_atomic_feature_file_discards_a_staged_group(tmp_path: Path) -> None:
    path = tmp_path / "f.h5"
    f = Features(np.ones((3, 2)), np.ones(3), np.ones(3), np.eye(3, 4), (40, 30))
    with FeatureFile(path, {"x": 1}) as ff:
        ff.write("sub/a.png", f)
        assert "sub/a.png" in ff and ff.names() == ["sub/a.png"]
    with h5py.File(path, "a") as h:  # what a kill during a write leaves behind
        h.create_group(f"{STAGING}/0").create_dataset("keypoints", data=np.zeros((1, 2)))
    with FeatureFile(path, {"x": 1}) as ff:
        assert ff.names() == ["sub/a.png"] and STAGING not in ff._h5
        got = ff.read("sub/a.png")
    np.testing.assert_array_equal(got.descriptors, f.descriptors)
    with h5py.File(path, "r") as h:
        assert h["sub/a.png/descriptors"].shape == (4, 3) and list(h["sub/a.png/image_size"]) == [40, 30]
        assert list(h.keys()) == ["sub"]


def _make_folder(root: Path, n: int) -> None:
    for i in range(n):
        write_png(root / f"part{i % 3}" / f"img_{i:03d}.png", np.rint(_image(64, 64, seed=i) * 255).astype(np.uint8))
    (root / "part0" / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")


_CLI_DETECT = DetectConfig(pyramid=False, detection_threshold=0.0, density=1.0, max_features=16)  # = the flags below


def _extract_cmd(onnx_path: Path, folder: Path, out: Path) -> list[str]:
    return [sys.executable, "-c", "from astrofeat.cli import main; main()", "extract", str(folder), "--model",
            str(onnx_path), "--out", str(out), "--single-scale", "--threshold", "0", "--top-k", "16",
            "--threads", "1"]


def _check_hloc(path: Path, names: set[str]) -> None:
    with h5py.File(path, "r") as h:
        found = set()
        h.visititems(lambda n, o: found.add(n) if isinstance(o, h5py.Group) and "keypoints" in o else None)
        assert found == names
        for n in names:
            g = h[n]
            assert set(g.keys()) == {"keypoints", "descriptors", "scores", "scales", "image_size"}
            k = g["keypoints"].shape[0]
            assert g["keypoints"].shape == (k, 2) and g["descriptors"].shape == (128, k) and k == 16
            assert g["scores"].shape == (k,) and g["scales"].shape == (k,) and list(g["image_size"]) == [64, 64]
            assert g["keypoints"].dtype == np.float32


def test_extract_resumes_after_a_kill(lafe, tmp_path: Path) -> None:
    folder, out = tmp_path / "images", tmp_path / "features.h5"
    _make_folder(folder, 200)
    names = {f"part{i % 3}/img_{i:03d}.png" for i in range(200)}
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(_extract_cmd(lafe["onnx"], folder, out), stderr=subprocess.PIPE, env=env)
    buf, done_seen = b"", 0
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:  # tqdm prints "...| 37/201 [..." on stderr
        buf += os.read(proc.stderr.fileno(), 4096)
        done_seen = max((int(c) for c in re.findall(rb"(\d+)/201 ", buf)), default=0)
        if done_seen >= 40:
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait(30)
    proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL, "the extraction finished before it could be killed"
    with h5py.File(out, "r") as h:  # readable, and every named group is complete
        partial = set()
        h.visititems(lambda n, o: partial.add(n) if isinstance(o, h5py.Group) and "image_size" in o else None)
    partial.discard(STAGING)
    # the bar counts part0/corrupt.png (first in sorted order), which writes no group: every other image
    # the bar had counted is in the file
    assert done_seen - 1 <= len(partial) < 200 and partial <= names
    _check_hloc(out, partial)
    run = subprocess.run([*_extract_cmd(lafe["onnx"], folder, out), "--no-progress"], capture_output=True,
                         text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr
    assert f"({200 - len(partial)} extracted now" in run.stdout and f"{len(partial)} already there" in run.stdout
    assert "1 image(s) could not be read" in run.stdout and "part0/corrupt.png" in run.stdout
    _check_hloc(out, names)
    with FeatureFile(out, OnnxExtractor(lafe["onnx"], _CLI_DETECT).config()) as ff:  # same settings
        assert len(ff.names()) == 200


def test_extract_stops_cleanly_on_sigterm_and_limit(lafe, tmp_path: Path) -> None:
    from astrofeat.deploy.extract import extract_to_file
    from astrofeat.deploy.inputs import collect_images as collect

    folder = tmp_path / "images"
    _make_folder(folder, 12)
    images = collect([folder])
    ex = OnnxExtractor(lafe["onnx"], SINGLE, threads=1)
    s = extract_to_file(images, ex, tmp_path / "f.h5", progress=False, limit=5, echo=lambda m: None)
    assert (s.extracted, s.stopped, s.complete) == (5, "limit", False)

    class Interrupting:  # delivers SIGTERM to this process during the third image
        name, calls = "x", 0

        def config(self):
            return ex.config()

        def extract(self, image):
            self.calls += 1
            if self.calls == 3:
                os.kill(os.getpid(), signal.SIGTERM)
            return ex.extract(image)

    s = extract_to_file(images, Interrupting(), tmp_path / "f.h5", progress=False, echo=lambda m: None)
    assert s.stopped == "signal SIGTERM" and s.extracted == 3 and s.already_done == 5
    s = extract_to_file(images, ex, tmp_path / "f.h5", progress=False, echo=lambda m: None)
    assert s.complete and s.extracted == 12 - 8 and list(s.failed) == ["part0/corrupt.png"]
    with pytest.raises(ValueError, match="another configuration"):
        extract_to_file(images, OnnxExtractor(lafe["onnx"], DetectConfig()), tmp_path / "f.h5", progress=False)


def test_bench_measures_each_method_in_its_own_process(lafe, tmp_path: Path) -> None:
    from astrofeat.deploy.bench import STAGES, BenchConfig, run_bench

    cfg = BenchConfig(size=64, threads=("1",), methods=(str(lafe["onnx"]), "rootsift"), count=4, source_size=96,
                      repeats=1, time_limit_s=5.0)
    res = run_bench(cfg, tmp_path / "bench", echo=lambda m: None)
    rows = {r["method"]: r for r in res.rows}
    assert set(rows) == {"lafe (onnx)", "RootSIFT"}
    for r in rows.values():
        assert r["images_timed"] == 3 and r["threads"] == 1 and 20 < r["peak_rss_mb"] < 4000
        assert abs(sum(r["stages_pct"].values()) - 100) < 1e-6 and all(r["stages_s"][s] >= 0 for s in STAGES)
        assert r["features"] == r["budget"] == 4
    assert not rows["lafe (onnx)"]["torch_imported"]  # the ONNX Runtime process never loads torch
    doc = json.loads((tmp_path / "bench" / "bench.json").read_text())
    assert len(doc["rows"]) == 2 and "| lafe (onnx) | 1 |" in (tmp_path / "bench" / "bench.md").read_text()


def test_bench_acceptance_checks() -> None:
    from astrofeat.deploy.bench import acceptance_checks

    def row(family, kind, runs, cpu, rss=150.0, precision="fp32", threads=1, sparse=0.002):
        return {"family": family, "kind": kind, "precision": precision, "threads": threads,
                "total_s": float(np.median(runs)), "total_s_per_run": runs, "cpu_total_s": cpu, "budget": 262,
                "method": f"{family} {kind} {precision}", "peak_rss_mb": rss, "stages_s": {"sparse": sparse}}

    def by_start(rows, start):
        return [c for c in acceptance_checks(rows) if c["check"].startswith(start)]

    # a load burst during LAFE's second run does not decide: the paired ratio is a median over runs
    rows = [row("lafe", "onnx", [0.03, 0.30, 0.03], 0.028), row("rootsift", "baseline", [0.06, 0.07, 0.06], 0.06),
            row("lafe", "torch", [0.08, 0.08, 0.08], 0.08, rss=420.0), row("hafe-r2d2", "torch", [2.0, 1.9, 2.1], 1.8)]
    half = by_start(rows, "LAFE ONNX fp32 (1 thread")[0]
    assert half["passed"] and half["ratios"]["paired"] == pytest.approx(0.5)
    assert by_start(rows, "sparse stage")[0]["passed"]
    assert by_start(rows, "LAFE (torch)")[0]["passed"]  # torch vs torch: 25x paired, 22.5x CPU
    lafe_ort = by_start(rows, "LAFE (ONNX Runtime)")[0]
    assert lafe_ort["passed"] and lafe_ort["ratios"]["cpu"] == pytest.approx(1.8 / 0.028)
    rows[1]["cpu_total_s"] = 0.05  # RootSIFT cheaper in CPU time: more than half of it fails
    assert not by_start(rows, "LAFE ONNX fp32 (1 thread")[0]["passed"]
    # int8 faster than fp32: the check takes int8
    rows.append(row("lafe", "onnx", [0.02, 0.02, 0.02], 0.02, rss=260.0, precision="int8", sparse=0.004))
    best = by_start(rows, "LAFE ONNX int8 (1 thread")[0]
    assert best["passed"] and not by_start(rows, "sparse stage")[0]["passed"]
    mem = [c for c in acceptance_checks(rows) if "memory" in c["check"]]
    assert [c["passed"] for c in mem] == [True, False]  # ONNX Runtime processes only: fp32, int8 (250 MB)
    # two threads must be faster than one
    rows += [row("lafe", "onnx", [0.02, 0.025], 0.04, threads=2), row("rootsift", "baseline", [0.07, 0.07], 0.1,
                                                                      threads=2)]
    scaling = {c["check"].split(":")[0]: c["passed"] for c in acceptance_checks(rows) if "threads faster" in c["check"]}
    assert scaling == {"LAFE ONNX fp32": True, "RootSIFT": False}


def test_bench_exports_two_networks_of_one_family_to_their_own_files(tmp_path: Path) -> None:
    """Two LAFE checkpoints in one bench run (e.g. the shipped network beside a candidate) each get their own
    ONNX file carrying their own weights: a shared file name had made both rows time the last export."""
    import onnx

    from astrofeat.deploy.bench.plan import BenchConfig, prepare_methods
    from astrofeat.extract.onnx_graph import META_PREFIX
    from astrofeat.models.registry import read_checkpoint_meta

    ckpts = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        ckpts.append(str(save_checkpoint(build("lafe", overrides=["stem=s4dw"]).eval(), tmp_path / f"net{seed}",
                                         {"notes": "random, for tests"})))
    cfg = BenchConfig(methods=tuple(f"{c}:onnx" for c in ckpts), exporter="torchscript")
    methods = prepare_methods(cfg, tmp_path / "work", [], echo=lambda m: None)
    assert len({m.path for m in methods}) == 2 and all(m.family == "lafe" for m in methods)
    for m, c in zip(methods, ckpts):
        meta = {p.key: p.value for p in onnx.load(m.path, load_external_data=False).metadata_props}
        assert meta[META_PREFIX + "weights_sha256"] == read_checkpoint_meta(c)["weights_sha256"]


def test_bench_command_defaults_are_the_plans() -> None:
    from astrofeat.deploy.bench.plan import DEFAULT_METHODS
    from astrofeat.deploy.commands import BENCH_METHODS

    assert BENCH_METHODS == ",".join(DEFAULT_METHODS)


def test_bench_tiles_are_the_same_pixels_as_pgm_and_png(tmp_path: Path) -> None:
    """The generated frames: uncompressed PGM by default (a camera's raw frame), PNG on request, the same
    pixels either way; an unknown format is refused."""
    from astrofeat.deploy.bench.plan import make_tiles
    from astrofeat.io import read_image

    pgm = make_tiles(tmp_path / "pgm", 3, 80, seed=4)
    png = make_tiles(tmp_path / "png", 3, 80, seed=4, frame_format="png")
    assert [p.suffix for p in pgm] == [".pgm"] * 3 and [p.suffix for p in png] == [".png"] * 3
    assert pgm[0].stat().st_size == len(b"P5\n80 80\n255\n") + 80 * 80  # header and raw bytes, nothing else
    for a, b in zip(pgm, png):
        ia, ib = read_image(a), read_image(b)
        assert ia.shape == (80, 80) and ia.dtype == np.uint8 and ia.std() > 5
        np.testing.assert_array_equal(ia, ib)
    with pytest.raises(ValueError, match="frame format"):
        make_tiles(tmp_path / "x", 1, 80, frame_format="jpg")


def test_sparse_descriptor_head_gives_the_dense_graphs_features(lafe) -> None:
    """LAFE's descriptor head at the keypoints' cells only: the same keypoints and scores as the whole
    graph, descriptors equal to float32 rounding, on one scale and on a pyramid."""
    for cfg in (SINGLE, DetectConfig(pyramid=True, min_size=64, detection_threshold=0.0)):
        head = OnnxExtractor(lafe["onnx"], cfg, threads=1)
        dense = OnnxExtractor(lafe["onnx"], cfg, threads=1, sparse_head=False)
        assert head.head is not None and dense.head is None
        # LAFE's qlt is ones: the detection graph leaves it out and the extractor hands a broadcast view
        assert head.head.qlt_ones and [o.name for o in head.detection_session.get_outputs()][:1] == ["det"]
        assert len(head.detection_session.get_outputs()) == 2
        for h, w in ((96, 128), (200, 184)):
            img = _image(h, w, seed=w)
            fa, fb = head.extract(img), dense.extract(img)
            np.testing.assert_array_equal(fa.keypoints, fb.keypoints)
            np.testing.assert_array_equal(fa.scores, fb.scores)
            np.testing.assert_array_equal(fa.scales, fb.scales)
            assert float(np.abs(fa.descriptors - fb.descriptors).max()) < 1e-5
    maps = head.detection_maps(resize_image(_image(96, 128, 1), 128, 96))
    assert set(maps) == {"det", "qlt", "feat"} and maps["feat"].shape[1:] == (12, 16)


@pytest.mark.parametrize("overrides", [["stem=s4", "det_head=girb"], ["stem=s4dw"], ["stem=s4dw", "desc_kernel=1"],
                                       ["stem=s4dw", "det_head=s4place"], ["stem=s4dw", "desc_blur=0.125"],
                                       ["stem=s4dw", "desc_blur=0.125", "input_norm=lit_mean"]])
def test_fast_stem_lafe_exports_and_runs_its_head_on_cells(tmp_path: Path, overrides: list) -> None:
    """LAFE with a stride-4 stem (model.config.stem=s4 with the GIRB detection block det_head=girb, the
    factored stem s4dw, and that with a pointwise descriptor head desc_kernel=1): ORT equals torch on the
    dense maps, the descriptor head is found and run on cells only, and the keypoints are the torch path's."""
    torch.manual_seed(1)
    model = build("lafe", overrides=overrides).eval()
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
            m.weight.data.uniform_(0.5, 1.5)  # the det block's zero-initialised scale too
    with torch.no_grad():
        model.detector.weight.mul_(30.0)
        if model.place4 is not None:  # zero-initialised: give the stride-4 place offsets a value to export
            model.place4.weight.normal_(0.0, 3.0)
    ckpt = save_checkpoint(model, tmp_path / "s4", {"notes": "random, for tests"})
    export_model(ckpt, tmp_path / "s4.onnx", exporter="torchscript")
    oex = OnnxExtractor(tmp_path / "s4.onnx", SINGLE, threads=1)
    assert oex.head is not None and oex.stride == 8 and oex.head.kernel == model.config.desc_kernel
    assert oex.head.blur == bool(model.config.desc_blur)  # the fixed 3x3 filter runs in the cell graph too
    tex = DenseExtractor(model, SINGLE)
    x = resize_image(_image(96, 128, seed=5), 128, 96)
    a, b = tex.dense_maps(x), OnnxExtractor(tmp_path / "s4.onnx", SINGLE, threads=1, sparse_head=False).dense_maps(x)
    for k in ("des", "det"):
        assert float(np.abs(a[k].reshape(b[k].shape) - b[k]).max()) < 1e-4, k
    img = _image(200, 184, seed=6)
    assert_same_features(tex.extract(img), oex.extract(img))


@pytest.mark.parametrize("overrides", [["stem=s4dw", "fine=true"],
                                       ["stem=s4dw", "fine=true", "desc_blur=0.125", "input_norm=lit_mean"]])
def test_fine_lafe_exports_with_its_stride4_descriptors(tmp_path: Path, overrides: list) -> None:
    """LAFE with the stride-4 decoder (model.config.fine; alone and with the shipped network's filter and input
    normalisation): the graph declares stride 4, its whole graph's maps are torch's, and the extractor cuts the
    graph before the decoder's descriptor residual (onnx_fine) and computes it at the keypoints only, with the
    whole graph's keypoints and descriptors (float32 rounding), on one scale and on a pyramid."""
    torch.manual_seed(2)
    model = build("lafe", overrides=overrides).eval()
    with torch.no_grad():
        model.detector.weight.mul_(30.0)
        for conv in (model.fine.descriptor, model.fine.place):  # zero-initialised: give them values to export
            conv.weight.normal_(0.0, 1.0)
    ckpt = save_checkpoint(model, tmp_path / "fine", {"notes": "random, for tests"})
    export_model(ckpt, tmp_path / "fine.onnx", exporter="torchscript")
    oex = OnnxExtractor(tmp_path / "fine.onnx", SINGLE, threads=1)
    whole = OnnxExtractor(tmp_path / "fine.onnx", SINGLE, threads=1, sparse_head=False)
    assert oex.head is None and oex.fine is not None and oex.stride == 4 and not whole.sparse
    assert oex.fine.weight.shape == (model.config.descriptor_dim, model.config.fine_width)
    tex = DenseExtractor(model, SINGLE)
    x = resize_image(_image(96, 128, seed=5), 128, 96)
    a, b = tex.dense_maps(x), whole.dense_maps(x)
    assert b["des"].shape[-2:] == (24, 32)
    for k in ("des", "det"):
        assert float(np.abs(a[k].reshape(b[k].shape) - b[k]).max()) < 1e-4, k
    maps = oex.detection_maps(x)  # det with the place offsets, des_8 before the residual, the decoder's h
    assert maps["coarse"].shape == (12, 16, model.config.descriptor_dim)  # channels-last
    assert maps["hidden"].shape == (24, 32, model.config.fine_width)
    np.testing.assert_allclose(maps["det"], b["det"], atol=1e-6, rtol=0)
    img = _image(200, 184, seed=6)
    assert tex.sparse  # the torch path computes the residual at the keypoints too (LAFE.forward(sparse=True))
    assert_same_features(tex.extract(img), oex.extract(img))
    from astrofeat.extract.detect import Level, feature_budget, sparse_from_levels

    lv = Level(128, 96, 1.0, 1.0)  # the torch path's sparse features are its dense map's, sampled
    dense = sparse_from_levels([tex.dense_maps(x)], [lv], 4, feature_budget(128, 96, SINGLE.density), SINGLE, (128, 96))
    sparse = tex.extract(x)
    np.testing.assert_array_equal(sparse.keypoints, dense.keypoints)
    assert float(np.abs(sparse.descriptors - dense.descriptors).max()) < 1e-5
    for cfg in (SINGLE, DetectConfig(pyramid=True, min_size=64, detection_threshold=0.0)):
        fa = OnnxExtractor(tmp_path / "fine.onnx", cfg, threads=1).extract(img)
        fb = OnnxExtractor(tmp_path / "fine.onnx", cfg, threads=1, sparse_head=False).extract(img)
        np.testing.assert_array_equal(fa.keypoints, fb.keypoints)
        np.testing.assert_array_equal(fa.scores, fb.scores)
        assert float(np.abs(fa.descriptors - fb.descriptors).max()) < 1e-5


def test_fine_descriptors_at_the_map_edges_equal_the_dense_map() -> None:
    """extract.fine.fine_descriptors against the dense decoder map written out in numpy (torch's 2x bilinear
    upsampling, the residual, the normalisation, sample_descriptors) at points on every edge and corner."""
    import torch.nn.functional as F

    from astrofeat.extract.detect import sample_descriptors
    from astrofeat.extract.fine import fine_descriptors

    rng = np.random.default_rng(3)
    coarse = rng.normal(size=(6, 5, 7)).astype(np.float32)
    hidden = rng.normal(size=(4, 10, 14)).astype(np.float32)
    weight, bias = rng.normal(size=(6, 4)).astype(np.float32), rng.normal(size=6).astype(np.float32)
    up = F.interpolate(torch.from_numpy(coarse)[None], size=(10, 14), mode="bilinear", align_corners=False)[0].numpy()
    dense = up + np.einsum("de,ehw->dhw", weight, hidden) + bias[:, None, None]
    dense /= np.maximum(np.linalg.norm(dense, axis=0, keepdims=True), 1e-12)
    xy = np.array([[0, 0], [55, 39], [0, 39], [55, 0], [3, 17], [21, 1], [54, 20], [30, 38], [13.7, 22.2]])
    xy = np.concatenate([xy, rng.uniform([0, 0], [56, 40], size=(50, 2))])
    c_hwc, h_hwc = coarse.transpose(1, 2, 0).copy(), hidden.transpose(1, 2, 0).copy()  # the function's layout
    got = fine_descriptors(c_hwc, h_hwc, weight, bias, 1e-12, xy)
    np.testing.assert_allclose(got, sample_descriptors(dense, xy, 4), atol=1e-5, rtol=0)
    assert fine_descriptors(c_hwc, h_hwc, weight, bias, 1e-12, np.zeros((0, 2))).shape == (0, 6)
    with pytest.raises(ValueError, match="2x decoder"):
        fine_descriptors(c_hwc, h_hwc[:9], weight, bias, 1e-12, xy)


def test_graphs_without_the_head_pattern_run_whole(tmp_path: Path) -> None:
    import onnx

    from astrofeat.extract.onnx_graph import OUTPUT_NAMES as OUTPUTS
    from onnx import TensorProto, helper

    from astrofeat.extract.onnx_head import split_descriptor_head

    # des straight from a convolution of the image: no GIRB head to split off
    w = np.random.default_rng(0).normal(size=(4, 1, 1, 1)).astype(np.float32)
    nodes = [helper.make_node("Conv", ["image", "w"], ["des"], strides=[8, 8], kernel_shape=[1, 1]),
             helper.make_node("Sigmoid", ["image"], ["det"]), helper.make_node("Identity", ["det"], ["qlt"])]
    graph = helper.make_graph(nodes, "g",
                              [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 1, None, None])],
                              [helper.make_tensor_value_info(n, TensorProto.FLOAT, None) for n in OUTPUTS],
                              [onnx.numpy_helper.from_array(w, "w")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    assert split_descriptor_head(model) is None
    onnx.save(model, str(tmp_path / "plain.onnx"))
    ex = OnnxExtractor(tmp_path / "plain.onnx", SINGLE)
    assert ex.head is None and ex.stride == 8 and len(ex.extract(_image(64, 64, 0))) > 0


def test_bench_times_peers_and_their_learned_matchers(tmp_path: Path) -> None:
    from astrofeat.deploy.bench import BenchConfig, run_bench
    from astrofeat.models.peers import PeerUnavailable, weight_file

    try:
        weight_file("xfeat")
        weight_file("xfeat-lighterglue")
    except PeerUnavailable as e:
        pytest.skip(str(e))
    cfg = BenchConfig(size=128, threads=("1",), methods=("xfeat+lightglue",), count=4, source_size=160,
                      repeats=1, time_limit_s=5.0)
    res = run_bench(cfg, tmp_path / "bench", echo=lambda m: None)
    (r,) = res.rows
    assert r["method"] == "XFeat + LighterGlue" and r["matcher"] == "lightglue" and r["pairs_timed"] == 2
    assert r["match_s"] > 0 and r["images_per_s"] == pytest.approx(1 / r["total_s"])
    md = (tmp_path / "bench" / "bench.md").read_text()
    assert "match (ms/pair)" in md and "images/s" in md


@pytest.mark.slow
def test_cli_export_with_torch_export_fp32_and_int8(tmp_path: Path) -> None:
    """`astrofeat export` through torch.export (minutes on 2 cores): parity at three sizes, then int8."""
    from typer.testing import CliRunner

    from astrofeat.cli import app

    torch.manual_seed(1)
    model = build("lafe").eval()
    ckpt = save_checkpoint(model, tmp_path / "ckpt")
    runner = CliRunner()
    res = runner.invoke(app, ["export", str(ckpt), "--out", str(tmp_path / "lafe.onnx")])
    assert res.exit_code == 0, res.output
    assert "dynamo exporter" in res.output and "stride 8" in res.output
    ex = OnnxExtractor(tmp_path / "lafe.onnx", SINGLE)
    tex = DenseExtractor(model, SINGLE)
    for h, w in SIZES:
        lv = tex.levels(w, h)[0]
        x = resize_image(_image(h, w, seed=w), lv.width, lv.height)
        a, b = tex.dense_maps(x), ex.dense_maps(x)
        for k in ("des", "det", "qlt"):
            assert float(np.abs(a[k].reshape(b[k].shape) - b[k]).max()) < 1e-4, (k, h, w)
    cal = tmp_path / "cal"
    for i in range(4):
        write_png(cal / f"c{i}.png", np.rint(_image(128, 128, seed=i) * 255).astype(np.uint8))
    res = runner.invoke(app, ["export", str(ckpt), "--out", str(tmp_path / "lafe-int8.onnx"), "--int8",
                              "--calibration", str(cal), "--calibration-size", "128"])
    assert res.exit_code == 0, res.output
    assert "int8: calibrated on 4 images" in res.output
    assert OnnxExtractor(tmp_path / "lafe-int8.onnx").precision == "int8"


def test_extract_detection_options() -> None:
    from astrofeat.config import ConfigError
    from astrofeat.deploy.extract import detect_config

    cfg = detect_config(top_k=5, overrides=["border=8", "detect.max_size=2048"])
    assert (cfg.density, cfg.max_features, cfg.border, cfg.max_size, cfg.pyramid) == (1.0, 5, 8, 2048, True)
    cfg = detect_config(density=0.002, threshold=0.2, pyramid=False)
    assert (cfg.density, cfg.max_features, cfg.detection_threshold, cfg.pyramid) == (0.002, None, 0.2, False)
    with pytest.raises(ConfigError, match="bogus"):
        detect_config(overrides=["bogus=1"])
    with pytest.raises(ValueError, match="--top-k"):
        detect_config(top_k=0)


@pytest.mark.parametrize("threshold, folded", [(20.0, True), (10.0, False)])
def test_softplus_rewrite_drops_torchs_guard_only_where_it_changes_nothing(tmp_path: Path, threshold: float,
                                                                        folded: bool) -> None:
    """torch exports softplus(x) as Where(x > 20, x, Softplus(x)); after the rewrite the guard is gone
    (the chain is x there in float32) and the graph gives the same values; a lower threshold stays."""
    import onnx
    from onnx import TensorProto, helper

    from astrofeat.deploy.export import rewrite_softplus

    nodes = [helper.make_node("Softplus", ["x"], ["sp"]),
             helper.make_node("Greater", ["x", "t"], ["big"]),
             helper.make_node("Where", ["big", "x", "sp"], ["y"]),
             helper.make_node("Neg", ["y"], ["z"])]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [None]),
                               helper.make_tensor_value_info("z", TensorProto.FLOAT, [None])],
                              [helper.make_tensor("t", TensorProto.FLOAT, [], [threshold])])
    path = tmp_path / "g.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    x = np.concatenate([np.linspace(-100, 100, 20001), [16.5, 17.0, 17.5, 20.0, 20.5, np.inf, -np.inf]]
                       ).astype(np.float32)
    want = np.where(x > threshold, x, np.logaddexp(0, x.astype(np.float64))).astype(np.float32)
    assert rewrite_softplus(path) == 1
    model = onnx.load(str(path))
    ops = [n.op_type for n in model.graph.node]
    assert "Softplus" not in ops and (("Where" in ops) != folded) and (("Greater" in ops) != folded)
    assert [i.name for i in model.graph.initializer if i.name == "t"] == ([] if folded else ["t"])
    y, z = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"x": x})
    np.testing.assert_allclose(y, want, rtol=1e-6, atol=1e-7)  # float32: 1 + e^-x rounds to 1
    np.testing.assert_array_equal(z, -y)
    assert np.array_equal(y[x > 17], x[x > 17])  # exactly x where the guard was
