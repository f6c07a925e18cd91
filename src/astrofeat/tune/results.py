"""Search results on disk: every trial's point and every reported validation.

Layout of a search's output directory (``astrofeat tune ... --out OUT``)::

    search_config.yaml    the fully resolved search config (what --resume and the report read)
    search_info.json      decision steps, concurrency, resources, nodes, Ray address
    trial_points.json     trial id -> point, written by the driver when a trial starts
    results.jsonl         one line per reported validation, appended by the driver as it arrives
    finished_trials.json  trial id -> {status, error}, written by the driver when a trial ends
    trials.csv, .json     one row per trial: id, status, score (best validation), steps, node, point
    results.csv           one row per report: trial, step, score, objective, metrics, node, point
    ray/                  the Ray Tune experiment (trial folders, checkpoints, experiment state)
    report/               the surrogate report (:mod:`astrofeat.tune.report`)

The three driver files are written synchronously by :class:`astrofeat.tune.search.ResultsCallback`
(Ray's own trial folders under ``ray/`` are copies synced in the background, so they can lag); the
tables are rebuilt from them whenever a trial ends and at the end of the search.
"""
from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any, Mapping

from astrofeat.io import atomic_write_text
from astrofeat.tune.spaces import SearchSpace

EXPERIMENT = "ray"
POINTS_FILE = "trial_points.json"
RESULTS_FILE = "results.jsonl"
FINISHED_FILE = "finished_trials.json"
TRIAL_FIELDS = ("trial_id", "status", "score", "best_step", "last_step", "reports", "stopped_early",
                "node_id", "hostname", "pid", "nodes", "error")
RESULT_FIELDS = ("trial_id", "step", "score", "objective", "node_id", "hostname", "pid", "resumed_from_step")
# Ray Tune's own bookkeeping in a result, left out of results.jsonl
RAY_KEYS = {"timestamp", "checkpoint_dir_name", "should_checkpoint", "done", "training_iteration", "date",
            "time_this_iter_s", "time_total_s", "config", "node_ip", "time_since_restore",
            "iterations_since_restore", "experiment_tag"}


def read_json(path: Path, default: Any) -> Any:
    """JSON of ``path``, or ``default`` if it is missing or unreadable (cut short by a killed driver)."""
    try:
        return json.loads(path.read_text()) if path.is_file() else default
    except (json.JSONDecodeError, OSError):
        return default


def read_jsonl(path: Path) -> list[dict]:
    rows = []
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:  # a line cut short by a killed driver
                continue
    return rows


def collect(out: str | Path, space: SearchSpace, r_max: int,
            live: Mapping[str, str] | None = None) -> tuple[list[dict], list[dict]]:
    """(trials, rows) of the search in ``out``: one dict per trial, one per reported validation.

    A trial's status is the one the driver recorded when it ended (TERMINATED or ERROR), else its live
    Ray status from ``live`` (RUNNING, PENDING), else TERMINATED if it reached ``r_max``, else
    UNFINISHED (the driver stopped first).
    """
    out = Path(out)
    points: dict = read_json(out / POINTS_FILE, {})
    finished: dict = read_json(out / FINISHED_FILE, {})
    by_step: dict[str, dict[int, dict]] = {}
    for r in read_jsonl(out / RESULTS_FILE):
        if "trial_id" in r and "step" in r:
            # a step reported twice (a finished trial replayed after a resume): the last report counts
            by_step.setdefault(str(r["trial_id"]), {})[int(r["step"])] = r
    trials, rows = [], []
    for trial_id in sorted(set(points) | set(by_step)):
        if trial_id not in points:
            continue  # a result without a known point cannot be placed in the space
        point = space.coerce(points[trial_id])
        reports = [by_step.get(trial_id, {})[s] for s in sorted(by_step.get(trial_id, {}))]
        ended = finished.get(trial_id) or {}
        status = ended.get("status") or (live or {}).get(trial_id)
        if status is None:
            status = "TERMINATED" if reports and reports[-1]["step"] >= r_max else "UNFINISHED"
        finite = [(float(r["objective"]), r["step"]) for r in reports if math.isfinite(float(r.get("objective", math.nan)))]
        best, best_step = max(finite) if finite else (None, None)
        last = reports[-1] if reports else {}
        trials.append({
            "trial_id": trial_id, "status": status, "score": best, "best_step": best_step,
            "last_step": last.get("step", 0), "reports": len(reports),
            "stopped_early": bool(status == "TERMINATED" and reports and last["step"] < r_max),
            "node_id": last.get("node_id", ""), "hostname": last.get("hostname", ""), "pid": last.get("pid", ""),
            "nodes": sorted({str(r["node_id"]) for r in reports if r.get("node_id")}),
            "error": ended.get("error") if status == "ERROR" else None, "params": point})
        rows += [{**r, "point": point} for r in reports]
    return trials, rows


def _csv(records: list[dict], fields: list[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    for r in records:
        w.writerow({k: (";".join(v) if isinstance(v, list) else "" if v is None else v) for k, v in r.items()})
    return buf.getvalue()


def write_results(out: str | Path, space: SearchSpace, r_max: int, live: Mapping[str, str] | None = None) -> list[dict]:
    """Write ``trials.csv``, ``trials.json`` and ``results.csv`` in ``out``; returns the trials."""
    out = Path(out)
    trials, rows = collect(out, space, r_max, live)
    names = space.names
    flat = [{**{k: t[k] for k in TRIAL_FIELDS}, **t["params"]} for t in trials]
    atomic_write_text(out / "trials.csv", _csv(flat, [*TRIAL_FIELDS, *names]))
    atomic_write_text(out / "trials.json", json.dumps(trials, indent=1, default=str) + "\n")
    extra = sorted({k for r in rows for k in r if k not in RESULT_FIELDS and k != "point"})
    flat_rows = [{**{k: v for k, v in r.items() if k != "point"}, **r["point"]} for r in rows]
    atomic_write_text(out / "results.csv", _csv(flat_rows, [*RESULT_FIELDS, *extra, *names]))
    return trials


def load_trials(out: str | Path) -> list[dict[str, Any]]:
    """The trials of a finished (or interrupted) search from ``out/trials.json``."""
    path = Path(out) / "trials.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no trials table; is {out} the --out of an `astrofeat tune` search?")
    return json.loads(path.read_text())


__all__ = ["collect", "write_results", "load_trials", "read_json", "read_jsonl", "EXPERIMENT", "POINTS_FILE",
           "RESULTS_FILE", "FINISHED_FILE", "TRIAL_FIELDS", "RAY_KEYS"]
