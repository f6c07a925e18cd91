"""``astrofeat export``, ``astrofeat extract`` and ``astrofeat bench``."""
from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

# astrofeat.deploy.bench.plan.DEFAULT_METHODS, spelled out so `astrofeat --help` imports nothing heavy
BENCH_METHODS = "lafe:onnx,rootsift,lafe:int8,xfeat+lightglue,disk-orig+lightglue,lafe:torch,hafe-r2d2:torch"


def export_cmd(
    model: str = typer.Argument(..., help="shipped network name (lafe, hafe-r2d2, ...), checkpoint folder, or "
                                          "an fp32 .onnx file to quantise with --int8"),
    out: Path = typer.Option(..., "--out", "-o", help="ONNX file to write (.onnx)"),
    int8: bool = typer.Option(False, "--int8", help="static int8 quantisation (QDQ, per-channel weights)"),
    calibration: Optional[str] = typer.Option(None, help="images for --int8 calibration: a pair dataset (its "
                                                         "train split), folder, .txt list or glob"),
    calibration_images: int = typer.Option(32, help="calibration images drawn from --calibration"),
    calibration_size: int = typer.Option(512, help="longer side the calibration images are resized to"),
    calibration_method: str = typer.Option("minmax", help="minmax, percentile or entropy"),
    per_channel: bool = typer.Option(True, "--per-channel/--per-tensor", help="weight scales per output channel"),
    exporter: str = typer.Option("dynamo", help="dynamo (torch.export) or torchscript (faster to run, same outputs)"),
    opset: int = typer.Option(18, help="ONNX opset"),
    random_init: bool = typer.Option(False, "--random-init",
                                     help="export MODEL (an architecture name) with random weights: for timing only"),
) -> None:
    """Export a network to ONNX (outputs des, det, qlt; dynamic batch, height and width), optionally
    int8-quantised with ONNX Runtime calibrated on real images. Evaluate the int8 file's accuracy with
    `astrofeat evaluate DATASET -m FP32.onnx -m INT8.onnx`."""
    from astrofeat.deploy.export import export_model

    res = export_model(model, out, int8=int8, calibration=calibration, calibration_images=calibration_images,
                       calibration_size=calibration_size, calibration_method=calibration_method,
                       per_channel=per_channel, random_init=random_init, opset=opset, exporter=exporter)
    typer.echo(f"{res.path}: {res.architecture}, {res.precision}, stride {res.metadata['stride']}, "
               f"{res.path.stat().st_size / 1e6:.2f} MB ({res.exporter} exporter)")
    if res.quantization:
        q = res.quantization
        typer.echo(f"int8: calibrated on {q['calibration_images']} images at {q['calibration_size']} px "
                   f"({q['calibration_method']}), {q['quantize_nodes']} quantised tensors, "
                   f"{q['fp32_bytes'] / 1e6:.2f} MB -> {q['int8_bytes'] / 1e6:.2f} MB")
        f = res.fidelity
        typer.echo(f"int8 vs fp32 on {f['images']} calibration images (medians): det max |diff| "
                   f"{f['det_max_abs']:.4f}, dense descriptor cosine {f['des_cosine']:.4f}, keypoints within "
                   f"1.5 px {100 * f['keypoint_agreement']:.1f} %, descriptor cosine at those "
                   f"{f['descriptor_cosine']:.4f}")


def extract_cmd(
    inputs: List[str] = typer.Argument(..., help="image folders (recursive), .txt lists of paths, globs or files"),
    model: str = typer.Option("lafe", "--model", "-m", help="shipped name, checkpoint folder, .onnx file or "
                                                             "baseline (rootsift, sift, orb, akaze)"),
    out: Path = typer.Option(..., "--out", "-o", help="HDF5 feature file (hloc layout); an existing one is resumed"),
    root: Optional[Path] = typer.Option(None, help="name images relative to this folder (default: each input's root)"),
    top_k: Optional[int] = typer.Option(None, "--top-k", help="features per image (default N = round(density h w))"),
    density: float = typer.Option(0.001, help="features per pixel when --top-k is not given (sec. III-D)"),
    threshold: Optional[float] = typer.Option(None, help="detection threshold of the NMS (default 0.5)"),
    pyramid: bool = typer.Option(True, "--pyramid/--single-scale", help="multi-scale image pyramid for networks"),
    detect: Optional[List[str]] = typer.Option(None, "--set", help="any detection setting, e.g. --set border=8"),
    threads: Optional[int] = typer.Option(None, help="inference threads (default: all cores)"),
    limit: Optional[int] = typer.Option(None, help="stop after this many new images (a re-run continues)"),
    overwrite: bool = typer.Option(False, help="replace a file made with other settings"),
    no_progress: bool = typer.Option(False, "--no-progress", help="no progress bar"),
) -> None:
    """Extract features of many images into one HDF5 file in the hloc layout (one group per image:
    keypoints (N, 2), descriptors (D, N), scores, scales, image_size). Resumes an interrupted run;
    unreadable images are reported and skipped."""
    from astrofeat.extract.methods import make_extractor
    from astrofeat.deploy.extract import detect_config, extract_to_file
    from astrofeat.deploy.inputs import collect_images
    from astrofeat.lock import file_lock

    images = collect_images(inputs, root)
    cfg = detect_config(top_k, density, threshold, pyramid, detect or [])
    extractor = make_extractor(model, cfg, threads)
    with file_lock(out, "extract"):
        summary = extract_to_file(images, extractor, out, overwrite=overwrite, progress=not no_progress, limit=limit,
                                  echo=lambda m: typer.echo(m, err=True))
    for line in summary.lines():
        typer.echo(line)
    if summary.stopped.startswith("signal"):
        raise typer.Exit(130)
    if summary.failed and not summary.extracted and not summary.already_done:
        raise typer.Exit(1)


def bench_cmd(
    out: Path = typer.Option(..., "--out", "-o", help="folder for bench.md, bench.json and the work files"),
    size: int = typer.Option(512, help="network input side, pixels (single scale)"),
    threads: str = typer.Option("1,all", help="thread counts, comma-separated; 'all' = every core"),
    methods: str = typer.Option(BENCH_METHODS,
                                help="comma-separated: NAME[:torch|:onnx|:int8] (shipped name or checkpoint), "
                                     "FILE.onnx, rootsift, sift, orb, akaze, xfeat, disk-orig; a +lightglue suffix "
                                     "times the learned matcher per image pair"),
    images: Optional[str] = typer.Option(None, help="image source (pair dataset, folder, list, glob); default: "
                                                    "tiles of the bundled Moon texture"),
    count: int = typer.Option(8, help="images per measurement (the first is a warm-up)"),
    source_size: int = typer.Option(1024, help="side of the generated tiles on disk"),
    frame_format: str = typer.Option("pgm", help="file format of the generated tiles: pgm (uncompressed, as a "
                                                 "camera frame) or png (the load stage then times a PNG decoder); "
                                                 "not used with --images"),
    repeats: int = typer.Option(5, help="round-robin runs of every measurement"),
    time_limit: float = typer.Option(30.0, help="seconds of timed work per measurement (at least 2 images)"),
    threshold: float = typer.Option(0.0, help="detection threshold (0: every method returns the full budget)"),
    exporter: str = typer.Option("dynamo", help="exporter for :onnx / :int8 methods: dynamo or torchscript"),
) -> None:
    """Per-image time split (load, resize, inference, sparse extraction, save) and peak resident memory
    of feature extraction, each method in a fresh process, 1 thread and all threads (sec. V-C)."""
    from astrofeat.deploy.bench import BenchConfig, run_bench
    from astrofeat.deploy.bench.plan import FRAME_FORMATS

    if frame_format not in FRAME_FORMATS:
        raise typer.BadParameter(f"--frame-format: one of {', '.join(FRAME_FORMATS)}, got {frame_format!r}")

    cfg = BenchConfig(size=size, threads=tuple(threads.split(",")), methods=tuple(m for m in methods.split(",") if m),
                      images=images, count=count, source_size=source_size, frame_format=frame_format, repeats=repeats,
                      time_limit_s=time_limit, threshold=threshold, exporter=exporter)
    res = run_bench(cfg, out, echo=lambda m: typer.echo(m, err=True))
    typer.echo(res.markdown)
    typer.echo(f"written: {res.paths['markdown']}, {res.paths['json']}")
    failed = [c for c in res.checks if not c["passed"]]
    if failed:
        typer.echo(json.dumps([c["check"] for c in failed]), err=True)


def register(app: typer.Typer) -> None:
    app.command("export")(export_cmd)
    app.command("extract")(extract_cmd)
    app.command("bench")(bench_cmd)
