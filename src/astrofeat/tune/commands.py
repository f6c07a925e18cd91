"""``astrofeat tune SEARCH_CONFIG [overrides] --out DIR`` and ``astrofeat tune report DIR``."""
from __future__ import annotations

import signal
from pathlib import Path
from typing import List, Optional

import typer
from typer.core import TyperGroup


class _RunByDefault(TyperGroup):
    """``astrofeat tune CONFIG ...`` means ``astrofeat tune run CONFIG ...``; ``report`` stays a command."""

    def parse_args(self, ctx, args):
        if args and args[0] not in self.commands and args[0] not in ("--help", "-h"):
            args = ["run", *args]
        return super().parse_args(ctx, args)


tune_app = typer.Typer(cls=_RunByDefault, no_args_is_help=True,
                       help="Hyperparameter search with Ray Tune: ASHA + GP Bayesian optimisation (Tables 4-6).")


@tune_app.command("run")
def run_cmd(
    config: Optional[Path] = typer.Argument(None, help="search config YAML (configs/search_*.yaml); with --resume "
                                            "it defaults to OUT/search_config.yaml"),
    overrides: Optional[List[str]] = typer.Argument(None, help="dot-list overrides, e.g. asha.r0=500 trials=81"),
    out: Path = typer.Option(..., "--out", help="results directory (trial tables, Ray experiment, report)"),
    trials: Optional[int] = typer.Option(None, "--trials", help="number of trials (overrides `trials`, paper: 243)"),
    address: Optional[str] = typer.Option(None, "--address", help="join a Ray cluster: `auto` or HOST:PORT "
                                          "(default: start Ray on this machine)"),
    resume: bool = typer.Option(False, "--resume", help="continue the interrupted search in --out"),
    cpus_per_trial: Optional[float] = typer.Option(None, "--cpus-per-trial", help="CPUs one trial needs"),
    gpus_per_trial: Optional[float] = typer.Option(None, "--gpus-per-trial", help="GPUs one trial needs"),
) -> None:
    """Run a search: each trial trains at a point of the space and reports validation every r0 steps."""
    from astrofeat.tune.config import CONFIG_FILE, load_search_config
    from astrofeat.lock import output_lock
    from astrofeat.tune.search import run_search

    ov = list(overrides or [])
    for key, value in (("trials", trials), ("ray.address", address), ("resources.cpus_per_trial", cpus_per_trial),
                       ("resources.gpus_per_trial", gpus_per_trial)):
        if value is not None:
            ov.append(f"{key}={value}")
    if config is None:
        if not resume:
            raise typer.BadParameter("give a SEARCH_CONFIG file (or --resume with the --out of a search)")
        config = out / CONFIG_FILE
    cfg = load_search_config(config, ov)
    # a SIGTERM (scheduler pre-emption, kill) ends the search like Ctrl-C: Ray is shut down, state kept
    signal.signal(signal.SIGTERM, lambda *_: signal.raise_signal(signal.SIGINT))
    with output_lock(out, "tune"):
        results = run_search(cfg, out, resume=resume)
    done = [t for t in results if t["status"] == "TERMINATED"]
    failed = [t for t in results if t["status"] == "ERROR"]
    scored = [t for t in results if t["score"] is not None]
    msg = f"{out}: {len(done)} of {cfg.trials} trials finished"
    if failed:
        msg += f", {len(failed)} failed"
    if scored:
        best = max(scored, key=lambda t: t["score"])
        msg += f"; best score {best['score']:.4g} (trial {best['trial_id']}, {best['params']})"
    if len(done) + len(failed) < cfg.trials:
        msg += f"; continue with: astrofeat tune --resume --out {out}"
    typer.echo(msg)


@tune_app.command("report")
def report_cmd(out: Path = typer.Argument(..., help="results directory of a search (its --out)")) -> None:
    """Fit the GP surrogate to a search's trials; write the table (Markdown, CSV) and partial-dependence plots."""
    from astrofeat.tune.report import write_report

    s = write_report(out)
    typer.echo((out / "report" / "table.md").read_text())
    typer.echo("plots: " + ", ".join(s["plots"]))


def register(app: typer.Typer) -> None:
    app.add_typer(tune_app, name="tune")
