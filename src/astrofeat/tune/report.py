"""The surrogate report of a finished search (sec. III-E-2, V-A, Tables 4-6).

A Gaussian process is fitted to every trial's score (the best validation it reached, stopped trials
included, as the optimiser saw them) over the unit cube of the search space: log-uniform parameters
in log space, integers as they are, categoricals label-encoded (:meth:`SearchSpace.normalise`). The
kernel is ``C * Matern(nu = 5/2, one length scale per parameter in [0.01, 100]) + White`` on
standardised scores. A long length scale means a small effect; 100, the bound, means negligible.

The table has the paper's columns: group, name, type, initial, range, length scale, the best trial's
value ("Result") and the surrogate-mean maximiser ("SMMM": the GP mean maximised over 10,000 random
points, the best few refined by L-BFGS-B on the continuous parameters, discrete ones rounded).
Partial-dependence plots show the GP mean as a function of one parameter (and of the pairs among the
parameters with the shortest length scales), averaged over the others drawn at random.

Files in ``OUT/report/``: ``table.md``, ``table.csv``, ``surrogate.json``, ``pd_1d.png``, ``pd_2d.png``.
"""
from __future__ import annotations

import csv
import io
import itertools
import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from astrofeat.io import atomic_write_bytes, atomic_write_text
from astrofeat.tune.spaces import SearchSpace, format_number

LENGTH_SCALE_BOUNDS = (1e-2, 1e2)


@dataclass
class Surrogate:
    """A fitted GP over the unit cube of ``space``.

    gp: the scikit-learn regressor. length_scales: (D,) per parameter, unit-cube units.
    noise_sd: standard deviation of the white noise in score units. X: (N, D) unit-cube inputs;
    y: (N,) scores.
    """

    space: SearchSpace
    gp: Any
    length_scales: np.ndarray
    noise_sd: float
    X: np.ndarray
    y: np.ndarray

    def mean(self, u: np.ndarray) -> np.ndarray:
        """(M,) GP mean at (M, D) unit-cube points ``u``."""
        return self.gp.predict(np.atleast_2d(u))


def fit_surrogate(space: SearchSpace, points: Sequence[dict], scores: Sequence[float], restarts: int = 8,
                  seed: int = 0) -> Surrogate:
    """Fit the GP of the module docstring to ``points`` (parameter dicts) and their ``scores``."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

    X = space.normalise(points)
    y = np.asarray(scores, float)
    if len(X) != len(y):
        raise ValueError(f"fit_surrogate: {len(X)} points but {len(y)} scores")
    ok = np.isfinite(y)
    X, y = X[ok], y[ok]
    if len(y) < 2:
        raise ValueError(f"fit_surrogate: need at least 2 trials with a finite score, got {len(y)}")
    d = len(space)
    kernel = (ConstantKernel(1.0, (1e-3, 1e3))
              * Matern(length_scale=np.ones(d), length_scale_bounds=LENGTH_SCALE_BOUNDS, nu=2.5)
              + WhiteKernel(1e-2, (1e-6, 1e1)))
    gp = GaussianProcessRegressor(kernel=kernel, normalize_y=True, n_restarts_optimizer=restarts, random_state=seed)
    with warnings.catch_warnings():
        # a length scale at its bound of 100 is a finding (negligible effect), not a problem
        warnings.simplefilter("ignore", ConvergenceWarning)
        gp.fit(X, y)
    k = gp.kernel_
    scales = np.atleast_1d(np.asarray(k.k1.k2.length_scale, float))
    if scales.size == 1:
        scales = np.full(d, float(scales[0]))
    y_sd = float(np.std(y)) or 1.0
    noise_sd = float(math.sqrt(k.k2.noise_level)) * y_sd
    return Surrogate(space, gp, scales, noise_sd, X, y)


def surrogate_maximiser(s: Surrogate, samples: int = 10000, refine: int = 5, seed: int = 0) -> tuple[np.ndarray, float]:
    """(u, mean): the unit-cube point maximising the GP mean, and that mean (SMMM).

    ``samples`` random points (discrete coordinates snapped) and the observed points are scored; the
    best ``refine`` are refined by L-BFGS-B over the continuous coordinates.
    """
    from scipy.optimize import minimize

    rng = np.random.default_rng(seed)
    U = np.concatenate([s.space.snap(rng.random((samples, len(s.space)))), s.X])
    mu = s.mean(U)
    order = np.argsort(mu)[::-1][:max(1, refine)]
    best_u, best_mu = U[order[0]].copy(), float(mu[order[0]])
    cont = [j for j, p in enumerate(s.space) if p.unit_grid() is None]
    if cont and refine > 0:
        for i in order:
            u0 = U[i].copy()

            def negative_mean(z, u0=u0):
                u = u0.copy()
                u[cont] = z
                return -float(s.mean(u[None])[0])

            r = minimize(negative_mean, u0[cont], method="L-BFGS-B", bounds=[(0.0, 1.0)] * len(cont))
            if -r.fun > best_mu:
                best_mu = float(-r.fun)
                best_u = u0.copy()
                best_u[cont] = np.clip(r.x, 0.0, 1.0)
    return best_u, best_mu


def partial_dependence(s: Surrogate, dims: Sequence[int], grids: Sequence[np.ndarray], background: np.ndarray,
                       chunk: int = 65536) -> np.ndarray:
    """GP mean averaged over ``background`` (B, D) points with coordinates ``dims`` set to every
    combination of ``grids``: array of shape ``tuple(len(g) for g in grids)``."""
    shape = tuple(len(g) for g in grids)
    combos = np.stack(np.meshgrid(*grids, indexing="ij"), -1).reshape(-1, len(dims))  # (G, len(dims))
    B = len(background)
    X = np.repeat(background[None], len(combos), 0)  # (G, B, D)
    X[:, :, list(dims)] = combos[:, None, :]
    X = X.reshape(-1, background.shape[1])
    mu = np.concatenate([s.mean(X[i:i + chunk]) for i in range(0, len(X), chunk)])
    return mu.reshape(len(combos), B).mean(1).reshape(shape)


def _grid(space: SearchSpace, j: int, n: int) -> np.ndarray:
    g = space.params[j].unit_grid()
    return g if g is not None else np.linspace(0.0, 1.0, n)


def _ticks(space: SearchSpace, j: int) -> tuple[np.ndarray, list[str]]:
    p = space.params[j]
    pos = p.unit_grid() if p.type == "cat" else np.linspace(0.0, 1.0, 5)
    if p.type == "int" and len(p.unit_grid()) <= 6:
        pos = p.unit_grid()
    return pos, [format_number(p.from_unit(u)) for u in pos]


def _plots(s: Surrogate, best_u: np.ndarray, smmm_u: np.ndarray, out: Path, pd_samples: int, pairs_of: int,
           seed: int, objective: str) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    space, d = s.space, len(s.space)
    rng = np.random.default_rng(seed)
    background = space.snap(rng.random((pd_samples, d)))
    written = []

    ncols = min(3, d)
    nrows = math.ceil(d / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.2 * nrows), squeeze=False)
    lo, hi = float(np.min(s.y)), float(np.max(s.y))
    for j, p in enumerate(space):
        ax = axes[j // ncols][j % ncols]
        g = _grid(space, j, 41)
        pd1 = partial_dependence(s, [j], [g], background)
        ax.scatter(s.X[:, j], s.y, s=10, color="0.6", alpha=0.6, label="trials")
        ax.plot(g, pd1, "o-" if p.unit_grid() is not None else "-", color="C0", lw=2, ms=4, label="GP mean (PD)")
        ax.axvline(smmm_u[j], color="C3", ls="--", lw=1, label="SMMM")
        ax.plot([best_u[j]], [hi], marker="*", color="C1", ms=12, ls="", label="best trial")
        pos, labels = _ticks(space, j)
        ax.set_xticks(pos, labels, fontsize=8)
        ax.set_xlim(-0.05, 1.05)
        ax.set_ylim(lo - 0.05 * (hi - lo + 1e-12), hi + 0.1 * (hi - lo + 1e-12))
        ax.set_title(f"{p.display} ({p.type}), length scale {s.length_scales[j]:.3g}", fontsize=9)
        if j % ncols == 0:
            ax.set_ylabel(objective, fontsize=9)
        if j == 0:
            ax.legend(fontsize=7, loc="lower right")
    for k in range(d, nrows * ncols):
        axes[k // ncols][k % ncols].set_visible(False)
    fig.suptitle("Partial dependence of the surrogate mean (others averaged)", fontsize=11)
    fig.tight_layout()
    written.append(_save(fig, out / "pd_1d.png"))
    plt.close(fig)

    # 2-D plots for the pairs among the parameters that matter most (shortest length scales)
    varied = [j for j in np.argsort(s.length_scales) if len(_grid(space, int(j), 2)) > 1]
    top = [int(j) for j in varied[:pairs_of]]
    pairs = list(itertools.combinations(top, 2))
    if pairs:
        ncols = min(3, len(pairs))
        nrows = math.ceil(len(pairs) / ncols)
        fig, axes = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 4.0 * nrows), squeeze=False)
        bg = background[:min(len(background), 128)]
        for k, (a, b) in enumerate(pairs):
            ax = axes[k // ncols][k % ncols]
            ga, gb = _grid(space, a, 25), _grid(space, b, 25)
            pd2 = partial_dependence(s, [a, b], [ga, gb], bg)
            if len(ga) > 1 and len(gb) > 1:
                cs = ax.contourf(ga, gb, pd2.T, levels=14, cmap="viridis")
            else:
                cs = ax.imshow(pd2.T, origin="lower", aspect="auto", cmap="viridis")
            fig.colorbar(cs, ax=ax, shrink=0.85)
            ax.scatter(s.X[:, a], s.X[:, b], s=8, c="w", edgecolors="k", linewidths=0.3, alpha=0.7)
            ax.plot([smmm_u[a]], [smmm_u[b]], marker="x", color="C3", ms=10, mew=2, ls="")
            ax.plot([best_u[a]], [best_u[b]], marker="*", color="C1", ms=12, ls="")
            for setter, j in ((ax.set_xticks, a), (ax.set_yticks, b)):
                pos, labels = _ticks(space, j)
                setter(pos, labels, fontsize=8)
            ax.set_xlabel(space.params[a].display)
            ax.set_ylabel(space.params[b].display)
        for k in range(len(pairs), nrows * ncols):
            axes[k // ncols][k % ncols].set_visible(False)
        fig.suptitle(f"Surrogate mean of {objective} over pairs (x: SMMM, star: best trial)", fontsize=11)
        fig.tight_layout()
        written.append(_save(fig, out / "pd_2d.png"))
        plt.close(fig)
    return written


def _save(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return atomic_write_bytes(path, buf.getvalue())


def report_table(space: SearchSpace, s: Surrogate, best: dict, smmm: dict) -> list[dict]:
    """One row per parameter with the paper's columns."""
    rows = []
    for j, p in enumerate(space):
        rows.append({"group": p.group, "name": p.display, "parameter": p.name, "type": p.type,
                     "initial": p.describe_initial(), "range": p.describe_range(),
                     "scale": float(s.length_scales[j]), "result": best[p.name], "smmm": smmm[p.name]})
    return rows


def _markdown(rows: list[dict], summary: dict) -> str:
    lines = [f"# Search report: {summary['name']}", "",
             f"- trials fitted: {summary['trials_fitted']} of {summary['trials']} "
             f"({summary['trials_stopped_early']} stopped early by ASHA, {summary['trials_failed']} failed)",
             f"- best trial: {summary['best_trial']} with {summary['objective']} {summary['best_score']:.4g}",
             f"- maximum surrogate mean (at the SMMM): {summary['smmm_mean']:.4g}; "
             f"noise sd {summary['noise_sd']:.3g}",
             "", "| Group | Name | Type | Initial | Range | Scale | Result | SMMM |",
             "|---|---|---|---|---|---|---|---|"]
    last = None
    for r in rows:
        group = r["group"] if r["group"] != last else ""
        last = r["group"]
        lines.append(f"| {group} | {r['name']} | {r['type']} | {r['initial']} | {r['range']} | "
                     f"{r['scale']:.3g} | {format_number(r['result'])} | {format_number(r['smmm'])} |")
    lines += ["", "Scale: GP length scale in the unit cube (log parameters in log space); longer = less "
              "effect, 100 = negligible. Result: the best trial's value. SMMM: surrogate-mean maximiser.", ""]
    return "\n".join(lines)


def write_report(out: str | Path) -> dict:
    """Fit the surrogate to the search in ``out`` and write ``out/report/``; returns the summary."""
    from astrofeat.tune.results import load_trials
    from astrofeat.tune.config import load_saved_config

    out = Path(out)
    cfg = load_saved_config(out)
    space = cfg.search_space()
    trials = load_trials(out)
    scored = [t for t in trials if t["score"] is not None and math.isfinite(t["score"])]
    if len(scored) < 2:
        raise ValueError(f"{out}: {len(scored)} trial(s) with a score; the surrogate needs at least 2")
    rp = cfg.report
    points = [space.coerce(t["params"]) for t in scored]
    s = fit_surrogate(space, points, [t["score"] for t in scored], rp.restarts, rp.seed)
    best_trial = max(scored, key=lambda t: t["score"])
    best = space.coerce(best_trial["params"])
    smmm_u, smmm_mean = surrogate_maximiser(s, rp.samples, rp.refine, rp.seed)
    smmm = space.denormalise(smmm_u)[0]
    objective = cfg.trial.objective_metric if cfg.trial.objective_mode == "max" else f"-{cfg.trial.objective_metric}"
    summary = {"name": cfg.name, "objective": objective, "trials": len(trials), "trials_fitted": len(scored),
               "trials_stopped_early": sum(bool(t.get("stopped_early")) for t in trials),
               "trials_failed": sum(t["status"] == "ERROR" for t in trials),
               "best_trial": best_trial["trial_id"], "best_score": float(best_trial["score"]),
               "smmm_mean": smmm_mean, "noise_sd": s.noise_sd, "kernel": str(s.gp.kernel_),
               "length_scales": dict(zip(space.names, map(float, s.length_scales))), "best": best, "smmm": smmm}
    rows = report_table(space, s, best, smmm)
    rdir = out / "report"
    atomic_write_text(rdir / "table.md", _markdown(rows, summary))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(rdir / "table.csv", buf.getvalue())
    atomic_write_text(rdir / "surrogate.json", json.dumps(summary, indent=2, default=str) + "\n")
    best_u = space.normalise([best])[0]
    summary["plots"] = [str(p) for p in _plots(s, best_u, smmm_u, rdir, rp.pd_samples, rp.pd_pairs_of, rp.seed,
                                               objective)]
    return summary


__all__ = ["Surrogate", "fit_surrogate", "surrogate_maximiser", "partial_dependence", "report_table", "write_report"]
