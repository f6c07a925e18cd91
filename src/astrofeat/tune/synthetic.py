"""A cheap trial runner with a known optimum: tests the search machinery without training a network.

The objective of a point x with unit-cube coordinates u (:meth:`SearchSpace.normalise`) is a Gaussian
bump, rising along a learning curve as a trained network's M-Score would::

    f(u)        = peak * exp(-1/2 * sum_j w_j (u_j - u*_j)^2 / width^2)
    m_score(t)  = f(u) * (1 - exp(-t / tau)) + noise * N(0, 1)

``u*`` is ``optimum`` (default: the centre of every full range); ``w_j`` is ``relevance`` (default 1;
0 makes a parameter irrelevant, which the surrogate report must see as a long length scale). It also
reports ``val_loss = peak - m_score`` so LAFE-style searches (negated validation loss) run too.

It keeps its state (step) in the checkpoint directory and resumes from it, can sleep per step so
trials overlap on a cluster, fail on purpose (``fail_at_step``; counted per trial in
``fail_marker_dir`` so a retried attempt succeeds) and log every start (``start_log``) so a test can
tell a resumed trial from a re-run one.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, List, Mapping

import numpy as np

from astrofeat.io import atomic_write_text
from astrofeat.tune.spaces import SearchSpace


@dataclass
class SyntheticConfig:
    """Settings of the synthetic objective (see the module docstring).

    optimum: parameter -> value of the known optimum (missing: centre of the full range).
    relevance: parameter -> weight w_j (missing: 1). width: bump width in unit-cube units.
    peak: f at the optimum. noise: standard deviation of the per-validation noise.
    tau: learning-curve time constant in steps (0: a quarter of the trial's step budget).
    step_seconds: wall time spent per step. fail_at_step: raise at this step (0: never): the k-th
    trial to reach it fails on its first ``fail_attempts[k]`` attempts (trials beyond the list do not
    fail); counted in files under ``fail_marker_dir``.
    start_log: append one JSON line per runner start to this file (empty: no log).
    """

    optimum: Any = None  # mappings; typed Any so YAML may add keys (OmegaConf struct mode)
    relevance: Any = None
    width: float = 0.25
    peak: float = 1.0
    noise: float = 0.0
    tau: float = 0.0
    step_seconds: float = 0.0
    fail_at_step: int = 0
    fail_attempts: List[int] = field(default_factory=lambda: [1])
    fail_marker_dir: str = ""
    start_log: str = ""

    def check(self, space: SearchSpace, where: str = "trial.synthetic") -> "SyntheticConfig":
        for what in ("optimum", "relevance"):
            value = getattr(self, what) or {}
            if not isinstance(value, Mapping):
                raise ValueError(f"{where}.{what}: must map parameter names to values, got {value!r}")
            setattr(self, what, dict(value))
            unknown = sorted(set(getattr(self, what)) - set(space.names))
            if unknown:
                raise ValueError(f"{where}.{what}: {unknown} are not parameters of the space ({space.names})")
        for name, value in self.optimum.items():
            space[name].coerce(value)
        for name, value in self.relevance.items():
            if not isinstance(value, (int, float)) or value < 0:
                raise ValueError(f"{where}.relevance.{name}: must be a number >= 0, got {value!r}")
        if self.width <= 0 or self.noise < 0 or self.tau < 0 or self.step_seconds < 0:
            raise ValueError(f"{where}: need width > 0 and noise, tau, step_seconds >= 0")
        if any(n < 0 for n in self.fail_attempts):
            raise ValueError(f"{where}.fail_attempts: counts must be >= 0, got {self.fail_attempts}")
        if self.fail_at_step and not self.fail_marker_dir:
            raise ValueError(f"{where}.fail_marker_dir: needed to count failed attempts when fail_at_step is set")
        return self


def optimum_unit(space: SearchSpace, cfg: SyntheticConfig) -> np.ndarray:
    """(D,) unit-cube coordinates of the known optimum."""
    u = np.full(len(space), 0.5)
    optimum = cfg.optimum or {}
    for j, p in enumerate(space):
        if p.name in optimum:
            u[j] = p.to_unit(optimum[p.name])
        elif p.unit_grid() is not None:  # the centre of a discrete range is the middle value
            u[j] = space.snap(u[None])[0, j]
    return u


def objective(space: SearchSpace, cfg: SyntheticConfig, points: np.ndarray) -> np.ndarray:
    """f(u) of (N, D) unit-cube points ``points``: (N,) noise-free values of the fully trained bump."""
    u = np.atleast_2d(points)
    w = np.array([float((cfg.relevance or {}).get(n, 1.0)) for n in space.names])
    d2 = ((u - optimum_unit(space, cfg)[None]) ** 2 * w[None]).sum(1)
    return cfg.peak * np.exp(-0.5 * d2 / cfg.width ** 2)


def _point_key(point: Mapping[str, Any]) -> str:
    return hashlib.sha1(json.dumps(point, sort_keys=True, default=str).encode()).hexdigest()[:16]


class SyntheticRunner:
    """:class:`astrofeat.tune.trial.TrialRunner` over the synthetic objective."""

    STATE = "synthetic_state.json"

    def __init__(self, space: SearchSpace, cfg: SyntheticConfig):
        self.space, self.cfg = space, cfg.check(space)

    def __call__(self, request) -> Iterator[tuple[int, dict[str, float]]]:
        cfg, ckpt = self.cfg, Path(request.checkpoint_dir)
        ckpt.mkdir(parents=True, exist_ok=True)
        state_file = ckpt / self.STATE
        step = json.loads(state_file.read_text())["step"] if state_file.is_file() else 0
        key = _point_key(request.point)
        if cfg.start_log:
            line = json.dumps({"key": key, "point": request.point, "start_step": step, "pid": os.getpid(),
                               "host": socket.gethostname(), "time": time.time()}, default=str)
            with open(cfg.start_log, "a") as f:  # one short line per start: appends do not interleave
                f.write(line + "\n")
        value = float(objective(self.space, cfg, self.space.normalise([request.point]))[0])
        tau = cfg.tau or request.max_steps / 4
        while step < request.max_steps:
            step += 1
            if cfg.step_seconds:
                time.sleep(cfg.step_seconds)
            if step == cfg.fail_at_step and self._should_fail(key):
                raise RuntimeError(f"synthetic failure at step {step} (trial point {request.point})")
            if step % request.report_every == 0 or step == request.max_steps:
                seed = int(key, 16) + step
                noise = cfg.noise * float(np.random.default_rng(seed).standard_normal())
                m = value * (1.0 - math.exp(-step / tau)) + noise
                atomic_write_text(state_file, json.dumps({"step": step}))
                yield step, {"m_score": m, "val_loss": cfg.peak - m}

    def _should_fail(self, key: str) -> bool:
        d = Path(self.cfg.fail_marker_dir)
        d.mkdir(parents=True, exist_ok=True)
        slot_file = d / f"{key}.slot"
        if slot_file.is_file():
            slot = int(slot_file.read_text())
        else:
            for slot in range(len(self.cfg.fail_attempts)):
                try:  # claim the k-th failure slot atomically (trials run in parallel)
                    os.close(os.open(d / f"slot-{slot}", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
                    break
                except FileExistsError:
                    continue
            else:
                return False
            atomic_write_text(slot_file, str(slot))
        marker = d / f"{key}.failures"
        n = int(marker.read_text()) if marker.is_file() else 0
        if n >= self.cfg.fail_attempts[slot]:
            return False
        atomic_write_text(marker, str(n + 1))
        return True


__all__ = ["SyntheticConfig", "SyntheticRunner", "objective", "optimum_unit"]
