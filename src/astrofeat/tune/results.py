"""Search results on disk: every trial's config and every reported validation.

Layout of a search's output directory (``astrofeat tune ... --out OUT``)::

    search_config.yaml   the fully resolved search config (what --resume and the report read)
    ray/                 the Ray Tune experiment: one folder per trial (params.json, result.json,
                         latest checkpoint), experiment and searcher state
    trials.csv, .json    one row per trial: id, status, score (best validation), steps, node, point
    results.csv          one row per report: trial, step, score, objective, metrics, node, point
    report/              the surrogate report (:mod:`astrofeat.tune.report`)

The tables are rebuilt from ``ray/`` alone (:func:`collect`), during the search after every finished
trial and at its end, so they are current even if the driver was killed.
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
TRIAL_FIELDS = ("trial_id", "status", "score", "best_step", "last_step", "reports", "stopped_early",
                "node_id", "hostname", "pid", "nodes", "error")
RESULT_FIELDS = ("trial_id", "step", "score", "objective", "node_id", "hostname", "pid", "resumed_from_step")
# Ray Tune's own bookkeeping in result.json, left out of results.csv
_RAY_KEYS = {"timestamp", "checkpoint_dir_name", "should_checkpoint", "done", "training_iteration", "trial_id",
             "date", "time_this_iter_s", "time_total_s", "config", "node_ip", "time_since_restore",
             "iterations_since_restore", "experiment_tag"}


def _read_results(path: Path) -> list[dict]:
    rows = []
    if not path.is_file():
        return rows
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut short by a killed driver
            continue
    return rows


def collect(out: str | Path, space: SearchSpace, r_max: int,
            statuses: Mapping[str, str] | None = None) -> tuple[list[dict], list[dict]]:
    """(trials, rows) read from ``out/ray``: one dict per trial, one per reported validation.

    statuses: trial id -> status as the driver saw the trial end (TERMINATED, ERROR) or Ray reports it
    (RUNNING, PENDING); a missing one is TERMINATED if the trial reached ``r_max``, else UNFINISHED.
    """
    exp = Path(out) / EXPERIMENT
    trials, rows = [], []
    for d in sorted(p for p in exp.iterdir() if p.is_dir() and (p / "params.json").is_file()) if exp.is_dir() else []:
        try:
            params = json.loads((d / "params.json").read_text())
        except json.JSONDecodeError:
            continue
        point = space.coerce(params)
        by_step: dict[int, dict] = {}
        for r in _read_results(d / "result.json"):
            if "step" in r:
                by_step[int(r["step"])] = r  # a step reported twice (resumed trial): the last report counts
        trial_id = d.name
        reports = [by_step[s] for s in sorted(by_step)]
        if reports:
            trial_id = str(reports[-1].get("trial_id", trial_id))
        error = None
        if (d / "error.txt").is_file():
            text = (d / "error.txt").read_text().strip().splitlines()
            error = text[-1][:300] if text else "error"
        status = (statuses or {}).get(trial_id)
        if status is None:
            status = "TERMINATED" if reports and reports[-1]["step"] >= r_max else "UNFINISHED"
        objectives = [float(r.get("objective", -math.inf)) for r in reports]
        finite = [(o, r["step"]) for o, r in zip(objectives, reports) if math.isfinite(o)]
        best, best_step = max(finite) if finite else (None, None)
        last = reports[-1] if reports else {}
        trials.append({
            "trial_id": trial_id, "status": status, "score": best, "best_step": best_step,
            "last_step": last.get("step", 0), "reports": len(reports),
            "stopped_early": bool(status == "TERMINATED" and reports and last["step"] < r_max),
            "node_id": last.get("node_id", ""), "hostname": last.get("hostname", ""), "pid": last.get("pid", ""),
            "nodes": sorted({str(r.get("node_id", "")) for r in reports if r.get("node_id")}),
            "error": error if status == "ERROR" else None, "params": point, "dir": d.name})
        for r in reports:
            row = {k: r.get(k) for k in RESULT_FIELDS}
            row["trial_id"] = trial_id
            row.update({k: v for k, v in r.items() if k not in _RAY_KEYS and k not in RESULT_FIELDS
                        and k not in ("hostname", "pid")})
            row["point"] = point
            rows.append(row)
    return trials, rows


def _csv(records: list[dict], fields: list[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    for r in records:
        w.writerow({k: (";".join(v) if isinstance(v, list) else "" if v is None else v) for k, v in r.items()})
    return buf.getvalue()


def write_results(out: str | Path, space: SearchSpace, r_max: int,
                  statuses: Mapping[str, str] | None = None) -> list[dict]:
    """Write ``trials.csv``, ``trials.json`` and ``results.csv`` in ``out``; returns the trials."""
    out = Path(out)
    trials, rows = collect(out, space, r_max, statuses)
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


__all__ = ["collect", "write_results", "load_trials", "EXPERIMENT", "TRIAL_FIELDS"]
