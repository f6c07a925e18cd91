"""``astrofeat evaluate`` and ``astrofeat moon-hpatches``."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


def evaluate_cmd(
    dataset: Path = typer.Argument(..., help="pair dataset root, an HPatches sequence folder, or a folder of sequences"),
    overrides: Optional[List[str]] = typer.Argument(None, help="config overrides, e.g. match.ratio=0.9 detect.border=8"),
    method: List[str] = typer.Option(["rootsift"], "--method", "-m",
                                     help="baseline (rootsift, sift, orb, akaze), pretrained peer (disk-orig, "
                                          "xfeat), shipped model name, checkpoint or .onnx file; NAME+lightglue "
                                          "matches that method with LightGlue; repeat for several"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder (features cache, CSV, tables, plots, report)"),
    split: Optional[str] = typer.Option("test", help="dataset split to evaluate; 'all' for every pair"),
    max_pairs: Optional[int] = typer.Option(None, help="evaluate this many evenly spaced pairs"),
    pyramid: bool = typer.Option(True, "--pyramid/--single-scale", help="multi-scale image pyramid for networks"),
    overwrite: bool = typer.Option(False, help="replace cached features made with another configuration"),
    config: Optional[Path] = typer.Option(None, help="YAML file with evaluation settings (eval config schema)"),
    no_progress: bool = typer.Option(False, "--no-progress", help="no progress bars"),
) -> None:
    """Evaluate feature extractors: M-Score, MMA, mAP, LE, pose failure rate and orientation error
    (paper sec. III-D, V-B); prints the summary table and the report path."""
    from astrofeat.config import load_config
    from astrofeat.eval.config import EvalConfig
    from astrofeat.eval.run import evaluate
    from astrofeat.lock import output_lock

    cli = [f"split={'null' if split in (None, 'all') else split}", f"detect.pyramid={str(pyramid).lower()}",
           f"overwrite={str(overwrite).lower()}", f"progress={str(not no_progress).lower()}"]
    if max_pairs is not None:
        cli.append(f"max_pairs={max_pairs}")
    cfg = load_config(EvalConfig, config, [*cli, *(overrides or [])])
    with output_lock(out, "evaluate"):
        result = evaluate(dataset, list(method), out, cfg, echo=lambda m: typer.echo(m, err=True))
    typer.echo(result.summary_md.read_text().split("\n## All metrics")[0].rstrip())
    typer.echo(f"\nper-pair results: {result.csv}")
    typer.echo(f"report: {result.report or '(disabled)'}")


def moon_hpatches_cmd(
    out: Path = typer.Argument(..., help="folder to write the sequences into"),
    viewpoint: int = typer.Option(3, help="v_moon_* sequences (random homographies)"),
    illumination: int = typer.Option(1, help="i_moon_* sequences (exposure changes)"),
    crop: int = typer.Option(384, help="reference image size, pixels"),
    seed: int = typer.Option(0),
) -> None:
    """Write HPatches-format sequences made from the bundled Moon texture (scikit-image, BSD-3)."""
    from astrofeat.data.hpatches import build_moon_sequences

    for f in build_moon_sequences(out, viewpoint, illumination, crop, seed):
        typer.echo(str(f))


def register(app: typer.Typer) -> None:
    app.command("evaluate")(evaluate_cmd)
    app.command("moon-hpatches")(moon_hpatches_cmd)
