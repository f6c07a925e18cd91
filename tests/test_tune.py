"""Hyperparameter search (issue 6): search spaces of Tables 4-6, ASHA + GP search on Ray Tune, resume
after a killed driver, a two-node loopback cluster, the surrogate report, and cleanup of every Ray
process and temporary file a test starts.

The search machinery runs on the synthetic runner (a known function through the same trial code); one
search runs real `astrofeat train` trials on tiny images. Ray processes are found and stopped by the
temporary folders each test gives them (never by name: other Ray users may share the machine).
"""
from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from astrofeat.config import ConfigError
from astrofeat.tune.config import AshaSection, ResourcesSection, load_search_config
from astrofeat.tune.report import fit_surrogate, surrogate_maximiser
from astrofeat.tune.spaces import ParameterSpec, SearchSpace
from astrofeat.tune.synthetic import SyntheticConfig, objective, optimum_unit

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
ASTROFEAT = Path(sys.executable).parent / "astrofeat"

# ------------------------------------------------------------------ Ray process bookkeeping


def _process_table() -> dict[int, tuple[int, list[str]]]:
    """pid -> (parent pid, command line) of every process, from /proc."""
    table = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
            stat = (d / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat[stat.rindex(")") + 2:].split()[1])
        table[int(d.name)] = (ppid, [c.decode(errors="replace") for c in cmd if c])
    return table


def ray_processes(root: str | Path) -> list[int]:
    """PIDs of processes whose command line mentions ``root`` (Ray's temp dir), and their descendants."""
    root, table = str(root), _process_table()
    found = {pid for pid, (_, cmd) in table.items() if any(root in a for a in cmd)}
    grew = True
    while grew:
        more = {pid for pid, (ppid, _) in table.items() if ppid in found} - found
        found |= more
        grew = bool(more)
    return sorted(found - {os.getpid()})


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


def stop_processes(pids: list[int], grace: float = 5.0) -> None:
    """SIGTERM the given processes (ours, by pid), then SIGKILL what is left after ``grace`` s."""
    for pid in pids:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGTERM)
    deadline = time.time() + grace
    while time.time() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.2)
    for pid in pids:
        if _alive(pid):
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
    deadline = time.time() + 5
    while time.time() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.2)


def wait_gone(root: Path, timeout: float = 20.0) -> list[int]:
    deadline = time.time() + timeout
    left = ray_processes(root)
    while left and time.time() < deadline:
        time.sleep(0.5)
        left = ray_processes(root)
    return left


def stray_temp_files() -> set[str]:
    """Temporary files trials and Ray Tune would leave in the system temp dir if not redirected."""
    tmp = Path(tempfile.gettempdir())
    return {str(p) for p in [*tmp.glob("astrofeat-trial-*"), *tmp.glob("_ray_lockfiles/*")]}


@pytest.fixture
def ray_root():
    """A short temp folder for Ray's files (Unix socket paths are limited); afterwards no process may
    still use it, it is removed, and no temporary file was left in the system temp dir."""
    root = Path(tempfile.mkdtemp(prefix="aft-", dir="/tmp"))
    before = stray_temp_files()
    try:
        yield root
    finally:
        import ray

        if ray.is_initialized():
            ray.shutdown()
        left = wait_gone(root)
        stop_processes(left)
        shutil.rmtree(root, ignore_errors=True)
        assert not left, f"Ray processes left running from {root}: {left}"
        assert not root.exists()
        assert stray_temp_files() <= before, stray_temp_files() - before


# ------------------------------------------------------------------ configs


def synthetic_yaml(path: Path, trials: int, space: list[dict], **sections) -> Path:
    doc = {"name": "synthetic-test", "trials": trials, "max_failures": 1, "space": space,
           "asha": {"eta": 3, "r0": 2, "r_max": 18}, "searcher": {"n_initial": 4, "gp_startup_trials": 4},
           "trial": {"runner": "synthetic", "synthetic": {"step_seconds": 0.01}},
           "report": {"restarts": 2, "samples": 2000, "pd_samples": 64}, "ray": {"verbose": 0}}
    for k, v in sections.items():
        doc[k] = {**doc.get(k, {}), **v} if isinstance(v, dict) else v
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


SMALL_SPACE = [
    {"name": "x", "key": "loss.config.alpha", "type": "uni", "initial": [0.4, 0.5], "range": [0.0, 1.0],
     "group": "loss", "label": "$\\alpha$"},
    {"name": "wd", "key": "train.weight_decay", "type": "log", "initial": [0.9e-6, 1.1e-6], "range": [1e-8, 1e-3],
     "group": "opt"},
    {"name": "n", "key": "loss.config.n_rep", "type": "int", "initial": [23, 25], "range": [16, 32], "group": "loss"},
    {"name": "h", "key": "loss.config.h", "type": "cat", "initial": [8], "range": [6, 8, 12], "group": "loss"},
    {"name": "synth", "key": "data.homography_pairs", "type": "cat", "initial": [False], "range": [False, True],
     "group": "data"},
]

#: Tables 4, 5 and 6: name -> (type, initial, range)
TABLES = {
    "search_hafe_disk.yaml": {
        "rho_fp": ("uni", [0.23, 0.27], [0.0, 0.5]), "h": ("cat", [8], [6, 8, 12]),
        "theta_M": ("log", [48, 52], [20, 500]), "epsilon": ("uni", [1.4, 1.6], [1.0, 5.0]),
        "wd": ("log", [0.9e-6, 1.1e-6], [1e-8, 1e-3]), "lambda_r": ("uni", [8, 12], [0, 20]),
        "lambda_p": ("uni", [0.45, 0.55], [0.2, 0.9]), "lambda_n": ("uni", [0.08, 0.12], [0.0, 0.3]),
        "synth": ("cat", [False], [False, True])},
    "search_hafe_r2d2.yaml": {
        "alpha": ("uni", [0.23, 0.27], [0.1, 1.0]), "beta": ("uni", [0.18, 0.22], [0.05, 0.5]),
        "kappa": ("uni", [0.58, 0.62], [0.5, 0.99]), "n_rep": ("int", [23, 25], [16, 32]),
        "r_pos": ("int", [1, 2], [1, 5]), "r_neg": ("int", [9, 11], [6, 20]),
        "wd": ("log", [0.9e-6, 1.1e-6], [1e-8, 1e-3]), "lambda_r": ("uni", [8, 12], [0, 20]),
        "lambda_p": ("uni", [0.45, 0.55], [0.2, 0.9]), "lambda_n": ("uni", [0.08, 0.12], [0.0, 0.3]),
        "synth": ("cat", [False], [False, True])},
    "search_lafe.yaml": {
        "arch": ("cat", ["mn2"], ["mn2", "mn3", "en0"]), "desc_se": ("cat", [True], [True, False]),
        "wd": ("log", [0.9e-8, 1.1e-8], [1e-9, 1e-5]), "lambda_g_st": ("uni", [1.08, 1.12], [1.0, 1.3]),
        "lambda_sigma_st": ("uni", [0.01, 0.02], [0.0, 0.1])},
}
MODEL = {"search_hafe_disk.yaml": ("hafe-disk", "disk"), "search_hafe_r2d2.yaml": ("hafe-r2d2", "r2d2"),
         "search_lafe.yaml": ("lafe", "distill")}


@pytest.mark.parametrize("name", sorted(TABLES))
def test_shipped_spaces_are_the_papers_tables(name):
    cfg = load_search_config(CONFIGS / name, ["trial.runner=synthetic"])
    space = cfg.search_space()
    assert {p.name: (p.type, p.initial, p.range) for p in space} == TABLES[name]
    assert cfg.trials == 243 and cfg.searcher.n_initial == 10
    assert (cfg.asha.eta, cfg.asha.r0, cfg.asha.r_max) == (3, 1500, 24000)
    assert cfg.asha.decision_steps() == [1500, 4500, 13500]
    assert cfg.trial.objective_metric == ("val_loss" if "lafe" in name else "m_score")
    # every key exists in the training config schema, for every choice and both ends of every range
    from astrofeat.train.config import load_train_config
    from astrofeat.tune.trainable import probe_points

    model, loss = MODEL[name]
    probes = probe_points(space)
    for p in space:
        visited = {repr(pt[p.name]) for pt in probes}
        assert visited >= {repr(p.coerce(v)) for v in (p.choices if p.type == "cat" else p.range)}
    for point in probes:
        load_train_config(None, [f"model.name={model}", f"loss.name={loss}", *space.overrides(point)])
    with pytest.raises(ConfigError):
        load_train_config(None, [f"model.name={model}", f"loss.name={loss}", "loss.config.no_such_key=1"])


def test_shipped_searches_check_their_datasets_before_rendering(tmp_path):
    """The shipped HAFE searches name placeholder datasets for synth=true: the driver's check stops at
    once with a clear message (before rendering the train config's world) and says how to go on."""
    from astrofeat.tune.trainable import TrainRunner

    cfg = load_search_config(CONFIGS / "search_hafe_r2d2.yaml")
    with pytest.raises(ConfigError, match=r"'synth' = true .*fixed=\{synth"):
        TrainRunner.from_search_config(cfg).prepare(cfg.search_space(), tmp_path / "out", 1500, 24000)
    assert not (tmp_path / "out").exists()
    bad = load_search_config(CONFIGS / "search_hafe_r2d2.yaml", ["fixed={synth: false}", "trial.overrides=[data.bogus=1]"])
    with pytest.raises(ConfigError, match="trial.overrides.*bogus"):
        TrainRunner.from_search_config(bad).prepare(bad.search_space(), tmp_path / "out", 1500, 24000)
    wrong = load_search_config(CONFIGS / "search_hafe_r2d2.yaml", ["fixed={synth: false}"])
    wrong.space[1].key = "loss.config.betta"
    with pytest.raises(ConfigError, match="parameter 'beta'.*betta"):
        TrainRunner.from_search_config(wrong).prepare(wrong.search_space(), tmp_path / "out", 1500, 24000)


def test_space_sampling_normalisation_and_overrides():
    space = SearchSpace([ParameterSpec(**p) for p in SMALL_SPACE])
    pts = space.initial_points(50, seed=3)
    for pt in pts:
        assert 0.4 <= pt["x"] <= 0.5 and 0.9e-6 <= pt["wd"] <= 1.1e-6 and 23 <= pt["n"] <= 25
        assert pt["h"] == 8 and pt["synth"] is False and isinstance(pt["n"], int)
    assert pts == space.initial_points(50, seed=3) and pts != space.initial_points(50, seed=4)
    u = space.normalise([{"x": 0.25, "wd": 1e-8, "n": 24, "h": 12, "synth": True},
                         {"x": 1.0, "wd": 10 ** -5.5, "n": 16, "h": 6, "synth": False}])
    assert np.allclose(u, [[0.25, 0.0, 0.5, 1.0, 1.0], [1.0, 0.5, 0.0, 0.0, 0.0]])
    back = space.denormalise(u)[1]
    assert back["n"] == 16 and back["h"] == 6 and back["synth"] is False and math.isclose(back["wd"], 10 ** -5.5)
    assert np.allclose(space.snap(np.array([[0.3, 0.3, 0.53, 0.6, 0.4]])), [[0.3, 0.3, 0.5, 0.5, 0.0]])
    assert space.overrides({"x": 0.5, "wd": 1e-8, "n": 20, "h": 12, "synth": True}) == [
        "loss.config.alpha=0.5", "train.weight_decay=1e-08", "loss.config.n_rep=20", "loss.config.h=12",
        "data.homography_pairs=true"]
    d = space.optuna_distributions()
    assert d["wd"].log and d["n"].low == 16 and list(d["h"].choices) == [6, 8, 12]


@pytest.mark.parametrize("bad, message", [
    ({"type": "normal"}, "type 'normal'"),
    ({"initial": [0.9, 1.2]}, "outside range"),
    ({"type": "log", "range": [0.0, 1.0]}, "low > 0"),
    ({"key": ""}, "key"),
    ({"name": "1x"}, "identifier"),
    ({"type": "cat", "initial": [7], "range": [6, 8]}, "not in range"),
    ({"type": "int", "initial": [1.5, 2], "range": [1, 5]}, "whole numbers"),
])
def test_bad_space_is_a_clear_error(tmp_path, bad, message):
    p = {**SMALL_SPACE[0], **bad}
    path = synthetic_yaml(tmp_path / "s.yaml", 3, [p])
    with pytest.raises(ConfigError, match=message) as e:
        load_search_config(path)
    assert str(path) in str(e.value)


def test_bad_search_settings_are_clear_errors(tmp_path):
    path = synthetic_yaml(tmp_path / "s.yaml", 3, SMALL_SPACE)
    with pytest.raises(ConfigError, match="not multiples"):
        load_search_config(path, ["asha.report_every=4"])  # decisions at 2 and 6
    with pytest.raises(ConfigError, match="bogus"):
        load_search_config(path, ["asha.bogus=1"])
    with pytest.raises(ConfigError, match="not parameters"):
        load_search_config(path, ["trial.synthetic.relevance={zz: 0}"])
    with pytest.raises(ConfigError, match="repeated"):
        synthetic_yaml(tmp_path / "d.yaml", 3, [SMALL_SPACE[0], {**SMALL_SPACE[1], "name": "x"}])
        load_search_config(tmp_path / "d.yaml")
    with pytest.raises(ConfigError, match="train_config"):
        load_search_config(path, ["trial.runner=astrofeat_train"])
    # a fixed parameter leaves the search and is set in every trial
    cfg = load_search_config(path, ["fixed={h: 12, synth: true}"])
    assert cfg.search_space().names == ["x", "wd", "n"] and cfg.fixed == {"h": 12, "synth": True}
    assert cfg.fixed_overrides() == ["loss.config.h=12", "data.homography_pairs=true"]
    with pytest.raises(ConfigError, match="fixed.h"):
        load_search_config(path, ["fixed={h: 7}"])
    with pytest.raises(ConfigError, match="not a parameter"):
        load_search_config(path, ["fixed={zz: 1}"])


def test_asha_rungs_match_ray():
    from ray.tune.schedulers import AsyncHyperBandScheduler

    for eta, r0, r_max, want in ((3, 1500, 24000, [1500, 4500, 13500]), (3, 2, 18, [2, 6]), (2, 5, 40, [5, 10, 20])):
        a = AshaSection(eta=eta, r0=r0, r_max=r_max)
        assert a.decision_steps() == want
        sched = AsyncHyperBandScheduler(time_attr="step", metric="score", mode="max", max_t=r_max, grace_period=r0,
                                        reduction_factor=eta, brackets=1)
        ray_rungs = sorted(milestone for milestone, _ in sched._brackets[0]._rungs)  # Ray's own milestones
        assert [m for m in ray_rungs if m < r_max] == want


def test_concurrency_from_resources():
    from astrofeat.tune.search import concurrency

    cluster = {"CPU": 16.0, "GPU": 6.0, "tune_slot": 2.0}
    assert concurrency(ResourcesSection(cpus_per_trial=2), cluster) == 8
    assert concurrency(ResourcesSection(cpus_per_trial=2, gpus_per_trial=1), cluster) == 6  # the paper's six GPUs
    assert concurrency(ResourcesSection(cpus_per_trial=1, custom={"tune_slot": 1}), cluster) == 2
    assert concurrency(ResourcesSection(cpus_per_trial=1, max_concurrent=3), cluster) == 3
    with pytest.raises(ValueError, match="GPU"):
        concurrency(ResourcesSection(gpus_per_trial=1), {"CPU": 4.0})


# ------------------------------------------------------------------ surrogate report


def test_surrogate_recovers_optimum_and_irrelevant_parameters(tmp_path):
    """f peaks at x = 0.3, wd = 1e-5; n, h and lam do not matter. The GP must find the optimum and give
    the irrelevant parameters the longest length scales (Tables 4-6 "Scale": 100 = negligible); the
    report of a search directory holding these trials says the same."""
    from astrofeat.config import save_config
    from astrofeat.tune.config import SearchConfig
    from astrofeat.tune.report import write_report

    specs = [ParameterSpec("x", "a.x", "uni", [0.4, 0.5], [0.0, 1.0], group="loss"),
             ParameterSpec("wd", "a.wd", "log", [1e-6, 1e-6], [1e-8, 1e-3], group="opt"),
             ParameterSpec("n", "a.n", "int", [20, 22], [16, 32], group="loss"),
             ParameterSpec("h", "a.h", "cat", [8], [6, 8, 12], group="loss"),
             ParameterSpec("lam", "a.lam", "uni", [8, 12], [0.0, 20.0], group="data", label="$\\lambda_r$")]
    space = SearchSpace(specs)
    cfg = SyntheticConfig(optimum={"x": 0.3, "wd": 1e-5}, relevance={"n": 0, "h": 0, "lam": 0}, width=0.3).check(space)
    rng = np.random.default_rng(0)
    points = space.denormalise(space.snap(rng.random((60, len(space)))))
    scores = objective(space, cfg, space.normalise(points)) + 0.01 * rng.standard_normal(60)
    s = fit_surrogate(space, points, scores, restarts=4, seed=0)
    relevant, irrelevant = s.length_scales[:2], s.length_scales[2:]
    assert irrelevant.min() > 10 * relevant.max(), s.length_scales
    assert irrelevant.min() > 50  # at (or near) the bound of 100
    u, mean = surrogate_maximiser(s, samples=10000, refine=5, seed=0)
    assert np.abs(u[:2] - optimum_unit(space, cfg)[:2]).max() < 0.05, u
    smmm = space.denormalise(u)[0]
    assert abs(smmm["x"] - 0.3) < 0.05 and abs(math.log10(smmm["wd"]) + 5) < 0.25
    assert abs(mean - 1.0) < 0.05

    # the same through the report of a search directory
    out = tmp_path / "search"
    search = SearchConfig(name="known-optimum", space=specs)
    search.trial.runner, search.report.restarts = "synthetic", 4
    save_config(search, out / "search_config.yaml")
    trials = [{"trial_id": f"t{i}", "status": "TERMINATED", "score": float(y), "stopped_early": False,
               "params": p} for i, (p, y) in enumerate(zip(points, scores))]
    (out / "trials.json").write_text(json.dumps(trials))
    summary = write_report(out)
    rows = list(csv.DictReader(open(out / "report" / "table.csv")))
    assert [r["parameter"] for r in rows] == space.names
    scale = {r["parameter"]: float(r["scale"]) for r in rows}
    assert min(scale["n"], scale["h"], scale["lam"]) > 10 * max(scale["x"], scale["wd"])
    assert abs(float(rows[0]["smmm"]) - 0.3) < 0.05 and abs(math.log10(float(rows[1]["smmm"])) + 5) < 0.25
    assert summary["best_trial"] == f"t{int(np.argmax(scores))}"
    table = (out / "report" / "table.md").read_text()
    assert "| loss | x | uni | 0.4–0.5 | 0–1 |" in table and "$\\lambda_r$" in table
    assert (out / "report" / "pd_1d.png").stat().st_size > 10_000 and (out / "report" / "pd_2d.png").is_file()


# ------------------------------------------------------------------ searches on Ray


def read_trials(out: Path) -> list[dict]:
    return json.loads((out / "trials.json").read_text())


def read_results(out: Path) -> list[dict]:
    """Every report, as the driver recorded it (OUT/results.jsonl)."""
    from astrofeat.tune.results import read_jsonl

    return read_jsonl(out / "results.jsonl")


def test_small_search_with_failures_writes_table_and_plots(tmp_path, ray_root):
    """9 trials, r0 = 2 steps, through run_search; one trial fails once (retried from its checkpoint),
    one fails every time (ERROR after max_failures retries) and the search still completes."""
    from astrofeat.tune.search import run_search

    markers = tmp_path / "failures"
    path = synthetic_yaml(tmp_path / "s.yaml", 9, SMALL_SPACE,
                          trial={"runner": "synthetic", "synthetic": {
                              "step_seconds": 0.01, "optimum": {"x": 0.3, "wd": 1e-6},
                              "relevance": {"n": 0.0, "synth": 0.0}, "fail_at_step": 5,
                              "fail_attempts": [1, 99], "fail_marker_dir": str(markers)}},
                          ray={"verbose": 0, "temp_dir": str(ray_root), "num_cpus": 2})
    cfg = load_search_config(path)
    out = tmp_path / "out"
    t0 = time.time()
    trials = run_search(cfg, out)
    elapsed = time.time() - t0
    assert len(trials) == 9 and (out / "trials.csv").is_file() and (out / "results.csv").is_file()
    status = [t["status"] for t in trials]
    assert status.count("ERROR") == 1 and status.count("TERMINATED") == 8, status
    failed = next(t for t in trials if t["status"] == "ERROR")
    assert "synthetic failure at step 5" in failed["error"]
    # the trial that failed once was retried from its step-4 checkpoint and finished; the other one
    # was tried 1 + max_failures = 2 times
    rows = read_results(out)
    retried = {r["trial_id"] for r in rows if r["resumed_from_step"] == 4}
    assert len(retried) == 1 and failed["trial_id"] not in retried
    assert next(t for t in trials if t["trial_id"] in retried)["last_step"] >= 6
    assert sorted(int(f.read_text()) for f in markers.glob("*.failures")) == [1, 2]
    # ASHA: trials are stopped only at decision steps 2 and 6; some ran to r_max = 18
    ok = [t for t in trials if t["status"] == "TERMINATED"]
    assert all(t["last_step"] in (2, 6, 18) for t in ok) and any(t["last_step"] == 18 for t in ok)
    assert any(t["stopped_early"] for t in ok)
    # the score is the best validation (running max of the objective)
    for t in ok:
        assert t["score"] == max(r["objective"] for r in rows if r["trial_id"] == t["trial_id"])
    # the first n_initial = 4 trials are the points drawn from the initial ranges
    first = cfg.search_space().initial_points(4, cfg.searcher.seed)
    assert all(any(t["params"] == p for t in trials) for p in first)
    info = json.loads((out / "search_info.json").read_text())
    assert info["concurrency"] == 2 and info["decision_steps"] == [2, 6]
    assert load_search_config(out / "search_config.yaml").trials == 9  # the resolved config is saved
    rep = out / "report"
    table = (rep / "table.md").read_text()
    assert "| Group | Name | Type | Initial | Range | Scale | Result | SMMM |" in table
    assert all(f"| {n} |" in table for n in ("$\\alpha$", "wd", "n", "h", "synth"))
    for png in ("pd_1d.png", "pd_2d.png"):
        assert (rep / png).stat().st_size > 10_000
    assert len((rep / "table.csv").read_text().splitlines()) == 1 + 5
    print(f"small search: {elapsed:.1f} s")
    # Ray's temporary folder for this search is gone (its processes are checked by the fixture)
    assert list(ray_root.iterdir()) == []


def reported_steps(out: Path, trial_id: str) -> dict[int, tuple]:
    rows = [r for r in read_results(out) if r["trial_id"] == trial_id]
    return {r["step"]: (r["score"], r["objective"], r["pid"]) for r in rows}


TINY_TRAIN = """\
# HAFE-R2D2, narrowed to 64 px crops of a tiny homography-pair set (a test, not a paper setting)
name: tiny-r2d2
model:
  name: hafe-r2d2
  config: {down: [8, 8, 8, 8, 8], up: [8, 8, 8], unet_out: 16, descriptor_dim: 16}
loss:
  name: r2d2
  config: {n_rep: 8, r_neg: 6, kappa_warmup_steps: 2}
data:
  datasets: [tiny]
  crop: 64
  val_max: 2
  workers: 0
  augment: {min_edge: 72, max_edge: 112}
train: {batch: 2, log_every: 1}
runtime: {bf16: "off", progress: false}
"""


@pytest.mark.slow
def test_small_search_trains_astrofeat_models(tmp_path, ray_root):
    """The astrofeat_train runner: 9 trials train a narrow HAFE-R2D2 on tiny images for up to 6 steps,
    validating M-Score every 2; relative dataset paths resolve where the search was started."""
    from astrofeat.data.homography_pairs import value_noise, write_homography_pairs
    from astrofeat.tune.search import run_search

    rng = np.random.default_rng(0)
    write_homography_pairs(tmp_path / "tiny", [value_noise(rng, 112, 112) for _ in range(6)], seed=0, val_pairs=2,
                           name="tiny")
    (tmp_path / "train.yaml").write_text(TINY_TRAIN)
    space = [{"name": "alpha", "key": "loss.config.alpha", "type": "uni", "initial": [0.23, 0.27], "range": [0.1, 1.0]},
             {"name": "kappa", "key": "loss.config.kappa", "type": "uni", "initial": [0.58, 0.62], "range": [0.5, 0.99]},
             {"name": "n_rep", "key": "loss.config.n_rep", "type": "int", "initial": [7, 8], "range": [6, 10]},
             {"name": "wd", "key": "train.weight_decay", "type": "log", "initial": [0.9e-6, 1.1e-6], "range": [1e-8, 1e-3]}]
    path = synthetic_yaml(tmp_path / "search.yaml", 9, space, asha={"eta": 3, "r0": 2, "r_max": 6},
                          trial={"runner": "astrofeat_train", "train_config": "train.yaml"},
                          ray={"verbose": 0, "temp_dir": str(ray_root), "num_cpus": 2})
    cwd = os.getcwd()
    os.chdir(tmp_path)  # `datasets: [tiny]` is relative to here
    try:
        t0 = time.time()
        trials = run_search(load_search_config(path), tmp_path / "out")
        elapsed = time.time() - t0
    finally:
        os.chdir(cwd)
    assert len(trials) == 9 and all(t["status"] == "TERMINATED" for t in trials), [t["error"] for t in trials]
    assert all(t["last_step"] in (2, 6) for t in trials) and any(t["last_step"] == 6 for t in trials)
    for t in trials:  # the score is the trial's best validation M-Score
        rows = [r for r in read_results(tmp_path / "out") if r["trial_id"] == t["trial_id"]]
        assert t["score"] == max(r["m_score"] for r in rows) and 0 <= t["score"] <= 1
        assert {r["step"] for r in rows} <= {2, 4, 6}
    assert (tmp_path / "out" / "report" / "table.md").is_file() and (tmp_path / "out" / "report" / "pd_1d.png").is_file()
    print(f"astrofeat-train search: {elapsed:.1f} s")


def _poll(predicate, timeout: float, what: str):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.mark.slow
def test_killed_driver_resumes_without_rerunning_finished_trials(tmp_path, ray_root):
    """Run `astrofeat tune` in a subprocess, SIGKILL it after two trials finished, `--resume`: the
    search completes, finished trials are neither restarted nor changed, unfinished ones continue."""
    starts = tmp_path / "starts.jsonl"
    path = synthetic_yaml(tmp_path / "s.yaml", 6, SMALL_SPACE,
                          searcher={"n_initial": 6, "gp_startup_trials": 6},
                          asha={"eta": 3, "r0": 2, "r_max": 18},
                          trial={"runner": "synthetic", "synthetic": {"step_seconds": 0.15, "start_log": str(starts)}},
                          ray={"verbose": 0, "temp_dir": str(ray_root), "num_cpus": 2}, report={"enabled": False})
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    log = open(tmp_path / "driver.log", "w")
    driver = subprocess.Popen([str(ASTROFEAT), "tune", str(path), "--out", str(out)], stdout=log, stderr=log, env=env)
    try:
        def progress():
            done = json.loads((out / "finished_trials.json").read_text()) if (out / "finished_trials.json").is_file() else {}
            reported = {r["trial_id"] for r in read_results(out)}
            return done if len(done) >= 2 and reported - set(done) else None
        _poll(progress, 180, "two finished trials and one running with a checkpoint")
        driver.send_signal(signal.SIGKILL)
        driver.wait(30)
    finally:
        if driver.poll() is None:
            driver.kill()
        log.close()
    # the local Ray started by the killed driver shares its fate
    assert wait_gone(ray_root) == []
    finished = json.loads((out / "finished_trials.json").read_text())
    before = {t: reported_steps(out, t) for t in finished}
    n_starts = len(starts.read_text().splitlines())
    r = subprocess.run([str(ASTROFEAT), "tune", "--resume", "--out", str(out)], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    trials = read_trials(out)
    assert len(trials) == 6 and all(t["status"] == "TERMINATED" for t in trials)
    for t in finished:  # kept as they were (a finished trial may repeat its last report, never train)
        assert reported_steps(out, t) == before[t]
    lines = [json.loads(line) for line in starts.read_text().splitlines()]
    by_id = {t["trial_id"]: t for t in trials}
    keys = {json.dumps(by_id[t]["params"], sort_keys=True) for t in finished}
    for line in lines[n_starts:]:  # starts after the resume: never a finished trial
        assert json.dumps(line["point"], sort_keys=True) not in keys
    assert any(line["start_step"] > 0 for line in lines[n_starts:])  # an unfinished trial continued
    assert (out / "trials.csv").read_text().count("\n") == 7
    assert ray_processes(ray_root) == []


def test_two_node_loopback_cluster_runs_trials_on_both_nodes(tmp_path, monkeypatch):
    """`ray start --head` and `ray start --address` (127.0.0.1, one CPU and one tune_slot each, their
    own temp dirs and ports): four trials needing a tune_slot each run on both nodes."""
    from astrofeat.tune.search import run_search

    head_dir = Path(tempfile.mkdtemp(prefix="afh-", dir="/tmp"))
    worker_dir = Path(tempfile.mkdtemp(prefix="afw-", dir="/tmp"))
    before = stray_temp_files()
    monkeypatch.setenv("RAY_TMPDIR", str(head_dir))  # the driver's Ray lock files
    try:
        head_port = start_loopback_cluster(head_dir, worker_dir)
        # no ASHA decision (r0 = r_max) and 3 s per trial: the first two trials must overlap
        path = synthetic_yaml(tmp_path / "s.yaml", 4, SMALL_SPACE, searcher={"n_initial": 4},
                              asha={"eta": 3, "r0": 6, "r_max": 6},
                              resources={"cpus_per_trial": 1, "custom": {"tune_slot": 1}},
                              trial={"runner": "synthetic", "synthetic": {"step_seconds": 0.5}},
                              ray={"verbose": 0, "address": f"127.0.0.1:{head_port}"}, report={"enabled": False})
        out = tmp_path / "out"
        trials = run_search(load_search_config(path), out)
        info = json.loads((out / "search_info.json").read_text())
        assert info["nodes"] == 2 and info["concurrency"] == 2
        assert len(trials) == 4 and all(t["status"] == "TERMINATED" for t in trials)
        nodes = {n for t in trials for n in t["nodes"]}
        assert len(nodes) == 2, [(t["trial_id"], t["nodes"], t["hostname"], t["pid"]) for t in trials]
    finally:
        import ray

        if ray.is_initialized():
            ray.shutdown()
        # stop exactly the processes of these two nodes (found by their temp dirs), the worker node first
        for d in (worker_dir, head_dir):
            stop_processes(ray_processes(d))
        left = ray_processes(head_dir) + ray_processes(worker_dir)
        shutil.rmtree(head_dir, ignore_errors=True)
        shutil.rmtree(worker_dir, ignore_errors=True)
    assert left == [], f"Ray processes left running: {left}"
    assert not head_dir.exists() and not worker_dir.exists()
    assert stray_temp_files() <= before, stray_temp_files() - before


def start_loopback_cluster(head_dir: Path, worker_dir: Path, tries: int = 3) -> int:
    """`ray start` a head and one worker node on 127.0.0.1, each with one CPU, one ``tune_slot`` and
    its own temp dir and ports (retried with new ports if one was taken meanwhile); returns the head port."""
    ray_bin = Path(sys.executable).parent / "ray"
    common = ["--node-ip-address=127.0.0.1", "--num-cpus=1", '--resources={"tune_slot": 1}', "--disable-usage-stats"]
    names = ("node-manager", "object-manager", "metrics-export", "runtime-env-agent", "dashboard-agent-grpc",
             "dashboard-agent-listen")
    error = ""
    for _ in range(tries):
        ports = free_ports(1 + 2 * len(names))
        head_port = ports[0]
        nodes = [(head_dir, ["--head", f"--port={head_port}", "--include-dashboard=false"], ports[1:7]),
                 (worker_dir, [f"--address=127.0.0.1:{head_port}"], ports[7:13])]
        ok = True
        for d, args, p in nodes:
            lo, hi = worker_range()
            env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_TMPDIR": str(d), "TMPDIR": str(d)}
            r = subprocess.run([str(ray_bin), "start", *args, f"--temp-dir={d}", *common,
                                *[f"--{n}-port={q}" for n, q in zip(names, p)],
                                f"--min-worker-port={lo}", f"--max-worker-port={hi}"],
                               capture_output=True, text=True, env=env, timeout=120)
            if r.returncode != 0:
                ok, error = False, r.stdout[-2000:] + r.stderr[-2000:]
                break
        if ok:
            return head_port
        for d in (worker_dir, head_dir):
            stop_processes(ray_processes(d))
    raise AssertionError(f"could not start a loopback Ray cluster: {error}")


def free_ports(n: int) -> list[int]:
    socks, ports = [], []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
            ports.append(s.getsockname()[1])
    finally:
        for s in socks:
            s.close()
    return ports


def worker_range(size: int = 40) -> tuple[int, int]:
    """A run of ``size`` free ports for a node's worker processes."""
    rng = np.random.default_rng()
    for _ in range(100):
        lo = int(rng.integers(20000, 30000))
        try:
            socks = []
            for p in range(lo, lo + size):
                s = socket.socket()
                s.bind(("127.0.0.1", p))
                socks.append(s)
            return lo, lo + size - 1
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port range")
