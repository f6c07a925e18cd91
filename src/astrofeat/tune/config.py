"""The typed search config (``astrofeat tune SEARCH_CONFIG [overrides]``, docs/tuning.md).

One YAML file (``configs/search_*.yaml``) holds the search space (Tables 4-6) and how to search it:
ASHA's rungs (sec. III-E-1), the Bayesian optimiser (sec. III-E-2), trial resources, and what a trial
trains. Every key is checked (:func:`astrofeat.config.load_config`); an unknown key or an
inconsistent value is an error naming the file and the key. The resolved config is saved beside
the results as ``search_config.yaml``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, List, Mapping, Sequence

from astrofeat.config import ConfigError, load_config, to_dict
from astrofeat.tune.spaces import ParameterSpec, SearchSpace
from astrofeat.tune.synthetic import SyntheticConfig

RUNNERS = ("astrofeat_train", "synthetic")
CONFIG_FILE = "search_config.yaml"  # the resolved config beside a search's results


@dataclass
class AshaSection:
    """ASHA in Ray Tune's stop variant (sec. III-E-1): every trial gets ``r0`` steps; at each rung
    ``r0 * eta^k < r_max`` only the top 1/eta of the trials that reached it continue; a trial ends at
    ``r_max``. Paper: eta 3, r0 1500, r_max 24000, so decisions at 1500, 4500 and 13500 steps.
    report_every: validation (report) interval in steps, 0 = r0; every decision step must be a
    multiple of it so decisions are taken on time."""

    eta: int = 3
    r0: int = 1500
    r_max: int = 24000
    report_every: int = 0

    @property
    def interval(self) -> int:
        return self.report_every or self.r0

    def decision_steps(self) -> list[int]:
        """Steps at which ASHA stops or continues a trial (the rungs below ``r_max``)."""
        # as Ray's AsyncHyperBandScheduler counts its rungs (one bracket)
        n = int(math.log(self.r_max / self.r0) / math.log(self.eta) + 1 + 1e-9)
        return [s for s in (self.r0 * self.eta ** k for k in range(n)) if s < self.r_max]


@dataclass
class SearcherSection:
    """Bayesian optimisation with a GP surrogate: Optuna's ``GPSampler`` (Matern 5/2 with ARD,
    log-EI) through Ray's ``OptunaSearch`` (sec. III-E-2; Ray no longer ships a scikit-optimize
    searcher). n_initial: first trials drawn from the ``initial`` ranges (paper: 10), enqueued
    before any GP proposal. gp_startup_trials: finished trials before the GP proposes points (until
    then, Optuna draws from the full ranges at random). seed: of both."""

    n_initial: int = 10
    gp_startup_trials: int = 10
    seed: int = 0


@dataclass
class ResourcesSection:
    """What one trial needs. Concurrency = how many such trials fit the cluster's totals at once
    (unless max_concurrent > 0 caps it). custom: Ray custom resources, e.g. ``{tune_slot: 1}``."""

    cpus_per_trial: float = 1.0
    gpus_per_trial: float = 0.0
    custom: Any = None  # a mapping; typed Any so YAML may add keys (OmegaConf struct mode)
    max_concurrent: int = 0


@dataclass
class TrialSection:
    """What a trial runs. runner: ``astrofeat_train`` (train ``train_config`` with the point's
    overrides; :mod:`astrofeat.tune.trainable`) or ``synthetic`` (:mod:`astrofeat.tune.synthetic`).
    train_config: path, relative to this file's folder (else to the working directory).
    overrides: dot-list overrides applied to every trial before the point's own.
    objective_metric, objective_mode: the validation metric and whether higher (max) or lower (min)
    is better; a trial's score is the best of its validations, negated for min (sec. III-E-2, V-A:
    M-Score for HAFE, the negated validation loss for LAFE). workdir: the folder relative paths
    in the train config and overrides refer to (empty: where the search is started; recorded)."""

    runner: str = "astrofeat_train"
    train_config: str = ""
    overrides: List[str] = field(default_factory=list)
    workdir: str = ""
    objective_metric: str = "m_score"
    objective_mode: str = "max"
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)


@dataclass
class RaySection:
    """address: empty = start Ray on this machine (``ray.init()``, no dashboard, temporary files in
    ``temp_dir`` or the system temp folder, removed afterwards); ``auto`` or ``HOST:PORT`` = join a
    cluster started with ``ray start``. num_cpus, num_gpus: for a local Ray, 0 = all found.
    state_save_s: period of Ray's experiment snapshot (what --resume reads); 0 = Ray's automatic
    period (>= 10 s; a snapshot also follows every trial checkpoint, and the driver records finished
    trials at once, so a killed search loses no finished trial). reuse_actors: run successive trials
    in the same worker processes (saves a process start per trial). verbose: Ray Tune's console
    verbosity 0-3."""

    address: str = ""
    temp_dir: str = ""
    num_cpus: int = 0
    num_gpus: int = 0
    state_save_s: float = 0.0
    reuse_actors: bool = True
    verbose: int = 1


@dataclass
class ReportSection:
    """The surrogate report written after the search (``astrofeat tune report``): GP fit with
    ``restarts`` optimiser restarts, SMMM search over ``samples`` random points refined from the
    best ``refine`` of them, partial dependence averaged over ``pd_samples`` points, 2-D plots for
    the pairs among the ``pd_pairs_of`` parameters with the shortest length scales."""

    enabled: bool = True
    restarts: int = 8
    samples: int = 10000
    refine: int = 5
    pd_samples: int = 256
    pd_pairs_of: int = 3
    seed: int = 0


@dataclass
class SearchConfig:
    """One hyperparameter search (Tables 4-6): ``trials`` trials (paper: 243) over ``space``; a
    failing trial is retried ``max_failures`` times and never ends the search. fixed: parameter ->
    value for parameters of ``space`` taken out of the search and set so in every trial (e.g.
    ``fixed={synth: false}`` on the command line)."""

    name: str = "search"
    trials: int = 243
    max_failures: int = 2
    space: List[ParameterSpec] = field(default_factory=list)
    fixed: Any = None  # a mapping; typed Any so YAML / overrides may add keys (OmegaConf struct mode)
    asha: AshaSection = field(default_factory=AshaSection)
    searcher: SearcherSection = field(default_factory=SearcherSection)
    resources: ResourcesSection = field(default_factory=ResourcesSection)
    trial: TrialSection = field(default_factory=TrialSection)
    ray: RaySection = field(default_factory=RaySection)
    report: ReportSection = field(default_factory=ReportSection)

    def search_space(self) -> SearchSpace:
        """The searched parameters (``space`` without the ``fixed`` ones)."""
        return SearchSpace([p for p in self.space if p.name not in (self.fixed or {})])

    def fixed_overrides(self) -> list[str]:
        """Train-config overrides of the ``fixed`` parameters (applied to every trial)."""
        full = SearchSpace(self.space)
        return [o for name, value in (self.fixed or {}).items() for o in full[name].overrides(value)]

    def check(self, where: str = "search config") -> "SearchConfig":
        """Raise ``ValueError`` naming ``where`` and the key for any inconsistent value."""
        full = SearchSpace(self.space, where=f"{where}: space")
        if self.fixed is None:
            self.fixed = {}
        if not isinstance(self.fixed, Mapping):
            raise ValueError(f"{where}: fixed must map parameter names to values, got {self.fixed!r}")
        self.fixed = dict(self.fixed)
        for name, value in self.fixed.items():
            if name not in full.names:
                raise ValueError(f"{where}: fixed.{name} is not a parameter of the space ({full.names})")
            try:
                self.fixed[name] = full[name].coerce(value)
            except ValueError as e:
                raise ValueError(f"{where}: fixed.{name}: {e}") from None
        space = SearchSpace([p for p in self.space if p.name not in self.fixed], where=f"{where}: space")
        a = self.asha
        if a.eta < 2:
            raise ValueError(f"{where}: asha.eta must be >= 2, got {a.eta}")
        if not 1 <= a.r0 <= a.r_max:
            raise ValueError(f"{where}: asha needs 1 <= r0 <= r_max, got r0={a.r0}, r_max={a.r_max}")
        if a.report_every < 0:
            raise ValueError(f"{where}: asha.report_every must be >= 0, got {a.report_every}")
        late = [s for s in a.decision_steps() if s % a.interval]
        if late:
            raise ValueError(f"{where}: decision steps {late} are not multiples of asha.report_every="
                             f"{a.interval}; ASHA would decide late")
        if self.trials < 1 or self.max_failures < 0:
            raise ValueError(f"{where}: need trials >= 1 and max_failures >= 0, got {self.trials}, {self.max_failures}")
        s = self.searcher
        if s.n_initial < 0 or s.gp_startup_trials < 0:
            raise ValueError(f"{where}: searcher.n_initial and gp_startup_trials must be >= 0")
        r = self.resources
        if r.custom is None:
            r.custom = {}
        if not isinstance(r.custom, Mapping) or not all(isinstance(v, (int, float)) for v in r.custom.values()):
            raise ValueError(f"{where}: resources.custom must map resource names to numbers, got {r.custom!r}")
        r.custom = {str(k): float(v) for k, v in r.custom.items()}
        if r.cpus_per_trial < 0 or r.gpus_per_trial < 0 or any(v < 0 for v in r.custom.values()):
            raise ValueError(f"{where}: resources must be >= 0")
        if r.cpus_per_trial == 0 and r.gpus_per_trial == 0 and not any(r.custom.values()):
            raise ValueError(f"{where}: a trial must need some resource (resources.cpus_per_trial > 0)")
        if r.max_concurrent < 0:
            raise ValueError(f"{where}: resources.max_concurrent must be >= 0 (0 = from resources)")
        t = self.trial
        if t.runner not in RUNNERS:
            raise ValueError(f"{where}: trial.runner {t.runner!r} is not one of {RUNNERS}")
        if t.objective_mode not in ("max", "min"):
            raise ValueError(f"{where}: trial.objective_mode must be max or min, got {t.objective_mode!r}")
        if t.runner == "astrofeat_train" and not t.train_config:
            raise ValueError(f"{where}: trial.train_config is needed by the astrofeat_train runner")
        if t.runner == "synthetic":
            t.synthetic.check(space, where=f"{where}: trial.synthetic")
        if t.synthetic.fail_at_step and t.synthetic.fail_at_step > a.r_max:
            raise ValueError(f"{where}: trial.synthetic.fail_at_step is beyond asha.r_max")
        if not 0 <= self.ray.verbose <= 3:
            raise ValueError(f"{where}: ray.verbose must be 0-3, got {self.ray.verbose}")
        if self.ray.state_save_s < 0:
            raise ValueError(f"{where}: ray.state_save_s must be >= 0")
        rp = self.report
        if rp.samples < 1 or rp.refine < 0 or rp.pd_samples < 1 or rp.pd_pairs_of < 0 or rp.restarts < 0:
            raise ValueError(f"{where}: report settings must be positive")
        return self


def _resolve_path(value: str, base: Path | None, what: str) -> str:
    p = Path(value).expanduser()
    if p.is_absolute():
        return str(p)
    candidates = ([base / p] if base is not None else []) + [Path.cwd() / p]
    for c in candidates:
        if c.exists():
            return str(c.resolve())
    raise ConfigError(f"{what}: {value} not found (looked in {', '.join(str(c.parent) for c in candidates)})")


def load_search_config(path: str | Path | None, overrides: Sequence[str] = (),
                       base: SearchConfig | dict | None = None) -> SearchConfig:
    """:class:`SearchConfig` from YAML ``path`` and dot-list ``overrides``, checked; the train config
    path is made absolute. Raises :class:`ConfigError` naming the file and the offending key."""
    where = str(path) if path is not None else "search config"
    cfg = load_config(SearchConfig, path, overrides, base=base)
    try:
        cfg.check(where)
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if cfg.trial.runner == "astrofeat_train":
        folder = Path(path).resolve().parent if path is not None else None
        cfg.trial.train_config = _resolve_path(cfg.trial.train_config, folder, f"{where}: trial.train_config")
    return cfg


def search_config_dict(cfg: SearchConfig) -> dict:
    """Plain-dict form (what travels to the trials and is saved as ``search_config.yaml``)."""
    return to_dict(cfg)


def load_saved_config(out: str | Path) -> SearchConfig:
    """The resolved config a search in ``out`` was run with."""
    path = Path(out) / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found; is {out} the --out of an `astrofeat tune` search?")
    return load_search_config(path)


__all__ = ["SearchConfig", "load_saved_config", "CONFIG_FILE", "AshaSection", "SearcherSection", "ResourcesSection", "TrialSection", "RaySection",
           "ReportSection", "RUNNERS", "load_search_config", "search_config_dict"]
