"""The ``astrofeat train`` trial runner: a trial trains ``trial.train_config`` at the point's overrides.

Each trial is one :class:`astrofeat.train.loop.Trainer` run in the trial's checkpoint directory with
``train.steps = r_max`` and validation (and a resumable checkpoint) every ``report_every`` steps; it
yields the validation metrics (``m_score`` for HAFE, ``val_loss`` / ``neg_val_loss`` for LAFE).
The trainer's exact resume makes a retried or resumed trial continue bit for bit.

:meth:`TrainRunner.prepare` runs once in the driver before the search: it checks that every
parameter's key exists in the train config (so a typo fails before 243 trials do), that the
datasets exist, and renders a ``data.render`` synthetic world once into ``OUT/data`` instead of once
per trial.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator, Sequence

from astrofeat.config import ConfigError
from astrofeat.tune.spaces import SearchSpace, format_value


def budget_overrides(report_every: int, max_steps: int) -> list[str]:
    """Train-config overrides that give a trial its step budget and validation interval."""
    return [f"train.steps={max_steps}", f"train.val_every={report_every}",
            f"train.checkpoint_every={report_every}", "runtime.progress=false"]


def probe_points(space: SearchSpace) -> list[dict]:
    """A few points that together take every parameter to both ends of its range and to every choice
    (and the initial lows): enough to check that the space fits a train config."""
    n = max([2] + [len(p.choices) for p in space if p.type == "cat"])
    points = [{p.name: (p.choices[k % len(p.choices)] if p.type == "cat" else p.coerce(p.range[k % 2]))
               for p in space} for k in range(n)]
    points.append({p.name: p.coerce(p.initial[0]) for p in space})
    return points


class TrainRunner:
    """:class:`astrofeat.tune.trial.TrialRunner` that trains with :mod:`astrofeat.train`.

    train_config: the base training YAML. overrides: dot-list overrides for every trial (before the
    point's own). threads: torch threads per trial (0: the train config's setting).
    """

    def __init__(self, train_config: str | Path, overrides: Sequence[str] = (), threads: int = 0,
                 workdir: str | Path | None = None):
        self.train_config = Path(train_config)
        self.overrides = list(overrides)
        self.threads = int(threads)
        self.workdir = Path(workdir) if workdir else None
        if not self.train_config.is_file():
            raise ConfigError(f"trial.train_config: {self.train_config} not found")

    @classmethod
    def from_search_config(cls, cfg) -> "TrainRunner":
        cpus = cfg.resources.cpus_per_trial
        return cls(cfg.trial.train_config, [*cfg.trial.overrides, *cfg.fixed_overrides()],
                   threads=int(cpus) if cpus >= 1 else 0,
                   workdir=cfg.trial.workdir or None)

    def resolve(self, point_overrides: Sequence[str], report_every: int, max_steps: int, device: str | None = None):
        """The :class:`TrainConfig` of one trial."""
        from astrofeat.train.config import load_train_config

        extra = budget_overrides(report_every, max_steps)
        if self.threads:
            extra.append(f"runtime.threads={self.threads}")
        if device:
            extra.append(f"runtime.device={device}")
        cfg = load_train_config(self.train_config, [*self.overrides, *point_overrides, *extra])
        return cfg.check()

    def prepare(self, space: SearchSpace, out: Path, report_every: int, max_steps: int) -> list[str]:
        """Check the space against the train config; render a ``data.render`` world once into
        ``out/data``. Returns overrides to add to every trial (``data.datasets=[...]``)."""
        try:
            self.resolve([], report_every, max_steps)
        except (ConfigError, ValueError) as e:
            raise ConfigError(f"{self.train_config} with trial.overrides {self.overrides}: {e}") from None
        for point in probe_points(space):
            try:
                self.resolve(space.overrides(point), report_every, max_steps)
            except (ConfigError, ValueError):
                for p in space:  # name the parameter that does not fit
                    try:
                        self.resolve(p.overrides(point[p.name]), report_every, max_steps)
                    except (ConfigError, ValueError) as e:
                        raise ConfigError(f"search space parameter {p.name!r} = {format_value(point[p.name])} "
                                          f"(overrides {p.overrides(point[p.name])}) does not fit "
                                          f"{self.train_config}: {e}") from None
                raise
        # datasets a choice names must exist (checked before a world is rendered, which takes long)
        for p in space:
            for v in (p.choices if p.type == "cat" and p.choice_overrides else []):
                c = self.resolve(p.overrides(v), report_every, max_steps)
                missing = [d for d in [*c.data.datasets, *c.data.val_datasets] if not self._exists(d)]
                if missing:
                    raise ConfigError(f"search space parameter {p.name!r} = {format_value(v)} trains on datasets "
                                      f"{missing}, which do not exist: set them in its choice_overrides, or take the "
                                      f"parameter out of the search (override `fixed={{{p.name}: ...}}`)")
        extra: list[str] = []
        cfg = self.resolve([], report_every, max_steps)
        if not cfg.data.datasets and cfg.data.render is not None:
            from astrofeat.world.job import render_dataset

            root = (Path(out) / "data").resolve()
            if not (root / "dataset.json").is_file():
                render_dataset(root, cfg.data.render)
            extra.append(f"data.datasets=[{root}]")
            self.overrides.extend(extra)
            cfg = self.resolve([], report_every, max_steps)
        missing = [d for d in [*cfg.data.datasets, *cfg.data.val_datasets] if not self._exists(d)]
        if missing:
            raise ConfigError(f"{self.train_config}: datasets {missing} do not exist")
        return extra

    def _exists(self, path: str) -> bool:
        p = Path(path)
        return p.exists() if p.is_absolute() or self.workdir is None else (self.workdir / p).exists()

    def __call__(self, request) -> Iterator[tuple[int, dict[str, float]]]:
        from astrofeat.train.loop import Trainer
        from astrofeat.train.state import STATE_FILE

        device = "cuda" if _trial_has_gpu() else None
        run = Path(request.checkpoint_dir).resolve()
        if self.workdir is not None and self.workdir.is_dir():
            # relative dataset / teacher paths mean what they mean where the search was started
            os.chdir(self.workdir)
        cfg = self.resolve(request.overrides, request.report_every, request.max_steps, device)
        seen: dict[int, dict] = {}
        trainer = Trainer(cfg, run, resume=(run / "last" / STATE_FILE).is_file(),
                          on_validation=lambda step, metrics: seen.__setitem__(step, dict(metrics)))
        while trainer.step < request.max_steps:
            target = min(request.max_steps, (trainer.step // request.report_every + 1) * request.report_every)
            trainer.fit(until=target)
            if trainer.step != target:
                raise RuntimeError(f"training stopped at step {trainer.step} before step {target} (interrupted)")
            metrics = seen.pop(target, None)
            if metrics is None:
                raise RuntimeError(f"{run}: no validation result at step {target}")
            yield target, {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float))}


def _trial_has_gpu() -> bool:
    try:
        import ray

        return ray.is_initialized() and bool(ray.get_gpu_ids())
    except Exception:  # outside a Ray worker
        return False


__all__ = ["TrainRunner", "budget_overrides", "probe_points"]
