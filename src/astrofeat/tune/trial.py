"""One trial of a search: train at a point of the space, report validation results to Ray Tune.

The search machinery talks to training through one small interface, :class:`TrialRunner`: given a
:class:`TrialRequest` (the point, its train-config overrides, the report interval, the step budget
and a checkpoint directory) it trains and yields ``(step, metrics)`` after every validation. Two
runners exist: :class:`astrofeat.tune.trainable.TrainRunner` (``astrofeat train``) and
:class:`astrofeat.tune.synthetic.SyntheticRunner` (a cheap known function, for tests).

:func:`run_trial` is the Ray Tune function trainable. It reports, at every validation,
``step`` (ASHA's time attribute), ``objective`` (the metric, negated for a ``min`` objective) and
``score`` = the running maximum of ``objective``: a trial's score is the best validation it reached
(sec. III-E-2: "the maximum M-Score reached by a trial during any validation run"), and ASHA and
the optimiser both see it. Each report carries a checkpoint of the runner's directory, so a trial
retried after a failure or resumed after the driver died continues where it was.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import socket
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Protocol

from astrofeat.tune.config import SearchConfig, load_search_config
from astrofeat.tune.spaces import SearchSpace

#: result keys the trial function sets; a runner metric of the same name is reported as runner_<name>
RESERVED = ("step", "score", "objective", "node_id", "hostname", "pid", "resumed_from_step")
TRIAL_STATE = "tune_trial.json"


@dataclass
class TrialRequest:
    """What a runner is asked to do.

    point: parameter name -> value (typed by the space). overrides: the point as train-config dot-list
    overrides. report_every: validate and yield every this many steps (and at ``max_steps``).
    max_steps: the trial's budget (ASHA's r_max). checkpoint_dir: the runner's own directory; if an
    earlier call left a state there, continue from it. Before a runner yields ``(step, metrics)`` the
    directory must hold a state it can resume from at ``step`` (it is copied right after the yield).
    """

    point: dict[str, Any]
    overrides: list[str]
    report_every: int
    max_steps: int
    checkpoint_dir: Path


class TrialRunner(Protocol):
    """Trains one trial; yields ``(step, metrics)`` after every validation (see :class:`TrialRequest`)."""

    def __call__(self, request: TrialRequest) -> Iterator[tuple[int, dict[str, float]]]: ...


def make_runner(cfg: SearchConfig, space: SearchSpace) -> TrialRunner:
    """The runner ``cfg.trial.runner`` names."""
    if cfg.trial.runner == "synthetic":
        from astrofeat.tune.synthetic import SyntheticRunner

        return SyntheticRunner(space, cfg.trial.synthetic)
    from astrofeat.tune.trainable import TrainRunner

    return TrainRunner.from_search_config(cfg)


def node_info() -> dict[str, Any]:
    """Where this process runs: Ray node id, host name and process id."""
    import ray

    node = ray.get_runtime_context().get_node_id() if ray.is_initialized() else ""
    return {"node_id": node, "hostname": socket.gethostname(), "pid": os.getpid()}


def run_trial(config: dict, search: dict, finished: str | None = None) -> None:
    """Ray Tune function trainable: ``config`` is the point, ``search`` the resolved search config.

    finished: the status the driver recorded for this trial before it was interrupted (a resumed
    search whose last Ray snapshot predates the trial's end), or None. A TERMINATED trial is not
    trained again: its last result is reported once more so Ray, ASHA and the optimiser see its score.
    The same happens when a restored trial's checkpoint is already at the end of its budget.
    """
    from ray import tune

    cfg = load_search_config(None, base=search)
    space = cfg.search_space()
    point = space.coerce({n: config[n] for n in space.names})
    metric, sign = cfg.trial.objective_metric, (1.0 if cfg.trial.objective_mode == "max" else -1.0)
    work = Path(tempfile.mkdtemp(prefix="astrofeat-trial-"))
    try:
        state = {"step": 0, "best": None, "last_result": None}
        checkpoint = tune.get_checkpoint()
        if checkpoint is not None:
            checkpoint.to_directory(str(work))
            state = json.loads((work / TRIAL_STATE).read_text())
        if finished == "ERROR":
            raise RuntimeError("this trial had failed before the search was interrupted; see its first error")
        reported = False
        if finished != "TERMINATED":
            resumed_from = int(state["step"])
            where = node_info()
            runner = make_runner(cfg, space)
            request = TrialRequest(point, space.overrides(point), cfg.asha.interval, cfg.asha.r_max, work / "runner")
            for step, metrics in runner(request):
                if metric not in metrics:
                    raise KeyError(f"the {cfg.trial.runner} runner reported {sorted(metrics)} without the objective "
                                   f"metric {metric!r} (trial.objective_metric)")
                objective = sign * float(metrics[metric])
                if math.isfinite(objective) and (state["best"] is None or objective > state["best"]):
                    state["best"] = objective
                result = {f"runner_{k}" if k in RESERVED else k: float(v) for k, v in metrics.items()
                          if isinstance(v, (int, float))}
                result.update(step=int(step), objective=objective,
                              score=state["best"] if state["best"] is not None else -math.inf,
                              resumed_from_step=resumed_from, **where)
                state.update(step=int(step), last_result=result)
                (work / TRIAL_STATE).write_text(json.dumps(state))
                tune.report(result, checkpoint=tune.Checkpoint.from_directory(str(work)))
                reported = True
        if not reported and state.get("last_result"):
            tune.report(state["last_result"])  # nothing left to train: Ray must still see the score
    finally:
        shutil.rmtree(work, ignore_errors=True)


__all__ = ["TrialRequest", "TrialRunner", "make_runner", "run_trial", "node_info", "RESERVED"]
