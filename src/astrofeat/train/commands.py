"""``astrofeat train CONFIG [overrides...] [--resume] [--out DIR] [--device cpu|cuda]``."""
from __future__ import annotations

import os
from pathlib import Path
from typing import List, Optional

import typer


def train_cmd(
    config: Optional[Path] = typer.Argument(None, help="training config YAML (configs/*.yaml); with --resume "
                                            "and --out it defaults to OUT/config.yaml"),
    overrides: Optional[List[str]] = typer.Argument(None, help="dot-list overrides, e.g. train.steps=100 data.crop=192"),
    out: Optional[Path] = typer.Option(None, "--out", help="run directory (default: runs/<config name>)"),
    resume: bool = typer.Option(False, "--resume", help="continue the run in --out from its last checkpoint"),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda (overrides runtime.device)"),
    stop_after: Optional[int] = typer.Option(None, "--stop-after", help="save and stop after this step "
                                             "(the step budget stays train.steps; resume later)"),
) -> None:
    """Train a network (HAFE with the R2D2 or DISK loss, or LAFE by distillation) on pair datasets.

    Under torchrun (WORLD_SIZE > 1) each process trains on its own GPU with DistributedDataParallel.
    """
    from contextlib import nullcontext

    from astrofeat.lock import output_lock
    from astrofeat.train.config import load_train_config
    from astrofeat.train.loop import train

    overrides = list(overrides or [])
    if config is not None and "=" in config.name and not config.is_file():
        # `astrofeat train --resume --out DIR train.steps=N`: the first override landed in CONFIG
        overrides.insert(0, str(config))
        config = None
    if config is None:
        if not (resume and out is not None):
            raise typer.BadParameter("give a CONFIG file (or --resume with --out of an existing run)")
        config = out / "config.yaml"
    if device is not None:
        overrides.append(f"runtime.device={device}")
    cfg = load_train_config(config, overrides)
    if out is None:
        out = Path("runs") / config.stem
    # one writer per run folder; under torchrun only rank 0 writes, so only it takes the lock
    with output_lock(out, "train") if int(os.environ.get("RANK", "0")) == 0 else nullcontext():
        if not resume and (out / "last").exists():
            raise typer.BadParameter(f"{out} already holds a run; pass --resume to continue it or choose another "
                                     f"--out", param_hint="--out")
        summary = train(cfg, out, resume=resume, until=stop_after)
    if int(os.environ.get("RANK", "0")) != 0:
        return
    best = summary["best"]
    msg = f"{out}: step {summary['step']}/{cfg.train.steps}, {summary['wall_time_s']:.0f} s"
    if best:
        msg += f", best {best['metric']} {best['value']:.4f} at step {best['step']}"
    if summary["skipped"]:
        msg += f", {summary['skipped']} non-finite steps skipped"
    typer.echo(msg)


def distill_bank_cmd(
    config: Path = typer.Argument(..., help="LAFE distillation config (cell detection and peak descriptor targets)"),
    overrides: Optional[List[str]] = typer.Argument(None, help="dot-list overrides, as for `astrofeat train`"),
    out: Path = typer.Option(..., "--out", help="bank folder (resumed if it holds a partial bank of these settings)"),
    size: int = typer.Option(..., "--size", help="training samples to store (crops of the training stream); more than a bank holds grows it, fewer than it has built cuts it"),
    batch: int = typer.Option(8, "--batch", help="teacher batch size"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar"),
    pairs: bool = typer.Option(False, "--pairs/--single", help="a pair bank: crops of the training pairs, the "
                               "teacher on image 1, image 2 and where each peak lands in it also stored "
                               "(for loss.config.pair_weight)"),
    pair_scale: float = typer.Option(1.0, "--pair-scale", help="with --pairs: image 2 also scaled by a factor "
                                     "log-uniform in [1/S, S] (1 = the paper's pipeline, which brings each pair to "
                                     "one scale)"),
) -> None:
    """Run a distillation config's teacher once on the first SIZE crops of its training stream and store
    its cell targets (train/teacher_bank.py); `distill.bank=OUT` then trains LAFE from them without
    running the teacher every step. Stops cleanly on Ctrl-C / SIGTERM; run again to finish."""
    from astrofeat.lock import output_lock
    from astrofeat.train.config import load_train_config
    from astrofeat.train.teacher_bank import build_bank

    cfg = load_train_config(config, list(overrides or []))
    try:
        with output_lock(out, "distill-bank"):
            doc = build_bank(cfg, out, size, batch=batch, progress=progress, pairs=pairs, pair_scale=pair_scale)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None
    state = "complete" if doc["done"] >= doc["size"] else "stopped; run again to finish"
    typer.echo(f"{out}: {doc['done']} of {doc['size']} crops ({state}); teacher {doc['teacher']}")


def stem_transfer_cmd(
    source: str = typer.Argument(..., help="a LAFE: shipped name (lafe, lafe-sm) or checkpoint folder"),
    bank: Path = typer.Option(..., "--bank", help="teacher bank whose crops train the stem (`astrofeat distill-bank`)"),
    out: Path = typer.Option(..., "--out", help="checkpoint folder to write (for train.init)"),
    steps: int = typer.Option(1500, "--steps", help="optimiser steps"),
    batch: int = typer.Option(16, "--batch", help="crops per step"),
    lr: float = typer.Option(3e-3, "--lr", help="Adam learning rate (cosine decay)"),
    stem_channels: int = typer.Option(48, "--stem-channels", help="hidden channels of the stride-4 stem"),
    stem: str = typer.Option("s4", "--stem", help="the new stem: s4 (6x6/4 conv + 3x3) or s4dw (its 3x3 factored)"),
    threads: int = typer.Option(0, "--threads", help="torch threads (0 = torch's default)"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar"),
) -> None:
    """Make the fast-stem LAFE (model.config.stem=s4 or s4dw) of SOURCE: its stride-8 blocks and heads, and a
    stride-4 stem trained to reproduce SOURCE's stride-4 features on the bank's crops
    (train/stem_transfer.py). Distil the result with `train.init=OUT model.config.stem=STEM`."""
    from astrofeat.train.stem_transfer import transfer_stem

    net = _transfer(
        "stem-transfer", source, out, threads, "relative error",
        lambda src, log: transfer_stem(src, bank, steps=steps, batch=batch, lr=lr, stem_channels=stem_channels,
                                       progress=progress, log=log, stem=stem),
        lambda log: (f"stem-transfer from {source}: stride-4 stem {stem} ({stem_channels} channels) regressed on "
                     f"{bank} for {steps} steps of {batch} crops, lr {lr}; final relative feature error "
                     f"{log[-1][2]:.4f}"), steps)
    typer.echo(f"{out}: LAFE with stem {stem} ({sum(p.numel() for p in net.parameters())} parameters)")


def _transfer(command: str, source: str, out: Path, threads: int, measure: str, run, notes, steps: int):
    """The stem / head transfer commands: load ``source``, ``run(network, log)`` under the output lock, save
    the checkpoint with ``notes(log)``, print a few logged steps; errors as the command's bad parameter."""
    import torch

    from astrofeat.lock import output_lock
    from astrofeat.models.registry import load, save_checkpoint

    if threads:
        torch.set_num_threads(threads)
    log: list = []
    try:
        src = load(source)
        with output_lock(out, command):
            net = run(src, log)
            save_checkpoint(net, out, meta={"steps": steps, "notes": notes(log) if log else ""})
    except (ValueError, FileNotFoundError) as e:
        raise typer.BadParameter(str(e)) from None
    shown = log[::max(1, len(log) // 6)]
    for step, loss, value in shown + ([log[-1]] if log and shown[-1] is not log[-1] else []):
        typer.echo(f"step {step}: loss {loss:.5g}, {measure} {value:.4f}")
    return net


def head_transfer_cmd(
    source: str = typer.Argument(..., help="a LAFE: shipped name (lafe, lafe-sm) or checkpoint folder"),
    bank: Path = typer.Option(..., "--bank", help="teacher bank whose crops train the head (`astrofeat distill-bank`)"),
    out: Path = typer.Option(..., "--out", help="checkpoint folder to write (for train.init or shipping)"),
    expansion: int = typer.Option(3, "--expansion", help="the new descriptor GIRB's expansion, below the "
                                                         "source's (session 10's lafe and lafe-sm: 6)"),
    steps: int = typer.Option(3000, "--steps", help="optimiser steps"),
    batch: int = typer.Option(16, "--batch", help="crops per step"),
    lr: float = typer.Option(1e-3, "--lr", help="Adam learning rate (cosine decay)"),
    threads: int = typer.Option(0, "--threads", help="torch threads (0 = torch's default)"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar"),
    unblur: bool = typer.Option(False, "--unblur", help="fold SOURCE's descriptor filter (model.config.desc_blur) "
                                                        "into the new head: it learns the filtered descriptors "
                                                        "and the result has no filter; EXPANSION may equal SOURCE's"),
) -> None:
    """Make the cheaper-head LAFE (model.config.desc_expansion=EXPANSION) of SOURCE: the source's most
    important hidden channels of the descriptor head kept, then the head trained to reproduce SOURCE's dense
    descriptors on the bank's crops, everything else frozen (train/head_transfer.py)."""
    from astrofeat.train.head_transfer import transfer_head

    net = _transfer(
        "head-transfer", source, out, threads, "mean cosine",
        lambda src, log: transfer_head(src, bank, expansion=expansion, steps=steps, batch=batch, lr=lr,
                                       progress=progress, log=log, unblur=unblur),
        lambda log: (f"head-transfer from {source}: descriptor GIRB pruned to expansion {expansion}"
                     f"{' without the source filter (--unblur)' if unblur else ''} and regressed "
                     f"on {bank} for {steps} steps of {batch} crops, lr {lr}; final mean cosine to the source's "
                     f"{'filtered ' if unblur else ''}descriptors {log[-1][2]:.4f}"), steps)
    typer.echo(f"{out}: LAFE with descriptor expansion {expansion} ({sum(p.numel() for p in net.parameters())} "
               f"parameters)")


def register(app: typer.Typer) -> None:
    app.command("train")(train_cmd)
    app.command("distill-bank")(distill_bank_cmd)
    app.command("stem-transfer")(stem_transfer_cmd)
    app.command("head-transfer")(head_transfer_cmd)
