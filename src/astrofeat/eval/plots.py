"""Figures of the evaluation (sec. V-B): metric distributions against view change (Figs. 5-7),
medians over light-change bins (Fig. 8), and an image pair with its detection map and verified
matches (Fig. 9). Inputs are ``pairs.csv`` rows (:mod:`astrofeat.eval.run`); every function writes one PNG.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

METRICS = (("m_score", "M-Score [%]", 100.0), ("mma", "MMA [%]", 100.0), ("le_px", "LE [px]", 1.0),
           ("orientation_error_deg", "orientation error [deg]", 1.0))
ALPHA_EDGES = (0, 5, 10, 20, 30, 45)
BETA_EDGES = (0, 10, 30, 60, 90, 120, 180)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _orientation(rows: list[dict]) -> np.ndarray:
    """Orientation errors with failures as inf and pairs without a pose evaluation as NaN."""
    out = []
    for r in rows:
        st = r.get("pose_status")
        out.append(r["orientation_error_deg"] if st == "ok" else (math.inf if st == "failed" else math.nan))
    return np.array(out, np.float64)


def _values(rows: list[dict], key: str, factor: float) -> np.ndarray:
    if key == "orientation_error_deg":
        return _orientation(rows)
    return np.array([r[key] for r in rows], np.float64) * factor


def view_bins(rows: list[dict]) -> tuple[list[str], list[list[dict]]] | None:
    """Group rows by |view change| into 5 deg bins (10 deg above a 60 deg range); None if unknown."""
    v = np.array([abs(r["view_change_deg"]) for r in rows], np.float64)
    if not np.isfinite(v).any():
        return None
    lo, hi = np.nanmin(v), np.nanmax(v)
    step = 5.0 if hi - lo <= 60 else 10.0
    edges = np.arange(math.floor(lo / step) * step, math.floor(hi / step) * step + 2 * step - 1e-9, step)
    labels, groups = [], []
    for a, b in zip(edges[:-1], edges[1:]):
        g = [r for r, x in zip(rows, v) if a <= x < b]
        if g:
            labels.append(f"{a:g}-{b:g}")
            groups.append(g)
    return labels, groups


def metric_violins(rows: list[dict], path: str | Path, title: str) -> Path:
    """Violin plots of M-Score, MMA, LE and orientation error per view-change bin (Figs. 5-7).

    Violins are Gaussian kernel density estimates of the finite values; the dot is the bin median
    (orientation: failures counted as infinitely large, a median among failures is drawn as a
    triangle at the top); numbers above give the failure rate of the bin. Without view changes
    (e.g. HPatches) the bins are the pairs' subsets."""
    plt = _plt()
    from matplotlib.ticker import FuncFormatter

    grouped = view_bins(rows)
    xlabel = "view angle change [deg]"
    if grouped is None:
        subsets = sorted({r["subset"] for r in rows})
        grouped = (subsets, [[r for r in rows if r["subset"] == s] for s in subsets])
        xlabel = "subset"
    labels, groups = grouped
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))
    pos = np.arange(1, len(groups) + 1)
    for ax, (key, name, factor) in zip(axes, METRICS):
        data = [_values(g, key, factor) for g in groups]
        log = key == "orientation_error_deg"
        if log:  # densities of log10 errors: the spread covers decades
            with np.errstate(invalid="ignore"):
                data = [np.log10(np.maximum(d, 1e-6)) for d in data]  # NaN stays NaN, inf stays inf
        finite = [d[np.isfinite(d)] for d in data]
        vp = [(p, f) for p, f in zip(pos, finite) if len(f) >= 2 and np.ptp(f) > 0]
        if vp:
            parts = ax.violinplot([f for _, f in vp], positions=[p for p, _ in vp], widths=0.8, showextrema=False)
            for b in parts["bodies"]:
                b.set_alpha(0.45)
        for p, d, f in zip(pos, data, finite):
            d = d[~np.isnan(d)]
            if len(d) == 0:
                continue
            med = float(np.median(d))  # failures (inf) count as infinitely large
            if math.isinf(med):
                ax.plot([p], [1.0], marker="^", color="tab:red", transform=ax.get_xaxis_transform(), clip_on=False)
            else:
                ax.plot([p], [med], "o", color="k", ms=4)
            if len(f) < 2 or np.ptp(f) == 0:
                ax.plot([p] * len(f), f, "_", color="tab:blue", ms=12)
        if log:
            if not any(len(f) for f in finite):
                ax.text(0.5, 0.5, "no pose evaluated", ha="center", va="center", transform=ax.transAxes)
            lo, hi = ax.get_ylim()
            nice = np.log10([m * 10.0 ** e for e in range(-4, 4) for m in (1, 2, 5)])
            ticks = nice[(nice >= lo) & (nice <= hi)]
            if len(ticks) >= 2:
                ax.set_yticks(ticks)
            ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{10 ** v:.3g}"))
            for p, g in zip(pos, groups):
                st = [r.get("pose_status") for r in g if r.get("pose_status") in ("ok", "failed")]
                if st:
                    ax.text(p, 1.02, f"{100 * st.count('failed') / len(st):.0f}%", ha="center", va="bottom",
                            fontsize=7, color="tab:red", transform=ax.get_xaxis_transform())
        ax.set_xticks(pos)
        ax.set_xticklabels(labels, rotation=45, ha="right", fontsize=8)
        ax.set_ylabel(name)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def has_light_change(rows: list[dict]) -> bool:
    a = np.array([r["light_alpha_deg"] for r in rows], np.float64)
    b = np.array([r["light_beta_deg"] for r in rows], np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    return bool(ok.any() and ((a[ok] != 0) | (b[ok] != 0)).any())


def light_medians(rows: list[dict], path: str | Path, title: str) -> Path:
    """Medians of M-Score, MMA, LE and orientation error in (|alpha|, |beta|) bins (Fig. 8); failures
    count as infinitely large orientation errors ('fail' where the median is among them)."""
    plt = _plt()
    a = np.abs(np.array([r["light_alpha_deg"] for r in rows], np.float64))
    b = np.abs(np.array([r["light_beta_deg"] for r in rows], np.float64))
    ae = list(ALPHA_EDGES) if np.nanmax(a) <= ALPHA_EDGES[-1] else list(ALPHA_EDGES[:-1]) + [math.ceil(np.nanmax(a)) + 1]
    be = list(BETA_EDGES)
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.9))
    for ax, (key, name, factor) in zip(axes, METRICS):
        vals = _values(rows, key, factor)
        grid = np.full((len(ae) - 1, len(be) - 1), np.nan)
        count = np.zeros_like(grid, dtype=int)
        for i in range(len(ae) - 1):
            for j in range(len(be) - 1):
                last_i, last_j = i == len(ae) - 2, j == len(be) - 2
                sel = ((a >= ae[i]) & ((a <= ae[i + 1]) if last_i else (a < ae[i + 1]))
                       & (b >= be[j]) & ((b <= be[j + 1]) if last_j else (b < be[j + 1])))
                v = vals[sel]
                v = v[~np.isnan(v)]
                count[i, j] = len(v)
                if len(v):
                    grid[i, j] = np.median(v)
        shown = np.where(np.isinf(grid), np.nan, grid)
        im = ax.imshow(shown, origin="lower", aspect="auto", cmap="viridis_r" if key in ("le_px", "orientation_error_deg") else "viridis")
        for i in range(grid.shape[0]):
            for j in range(grid.shape[1]):
                if count[i, j]:
                    txt = "fail" if np.isinf(grid[i, j]) else f"{grid[i, j]:.3g}"
                    ax.text(j, i, f"{txt}\n(n={count[i, j]})", ha="center", va="center", fontsize=6,
                            color="w" if not np.isnan(shown[i, j]) else "k")
        ax.set_xticks(np.arange(len(be) - 1))
        ax.set_xticklabels([f"{be[j]:g}-{be[j + 1]:g}" for j in range(len(be) - 1)], rotation=45, fontsize=7)
        ax.set_yticks(np.arange(len(ae) - 1))
        ax.set_yticklabels([f"{ae[i]:g}-{ae[i + 1]:g}" for i in range(len(ae) - 1)], fontsize=7)
        ax.set_xlabel("|beta| [deg]")
        ax.set_ylabel("|alpha| [deg]")
        ax.set_title(f"median {name}", fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def example_pair(image1: np.ndarray, image2: np.ndarray, kp1: np.ndarray, kp2: np.ndarray, matches: np.ndarray,
                 path: str | Path, title: str, heat1: np.ndarray | None = None, heat2: np.ndarray | None = None,
                 verified_label: str = "verified matches") -> Path:
    """Fig. 9: top, both images with their detection maps overlaid (or the keypoints where a method
    has no dense map); bottom, the pair side by side with the verified matches drawn.
    kp1 (K1, 2), kp2 (K2, 2), matches (M, 2) verified matches."""
    plt = _plt()
    h1, w1 = image1.shape
    h2, w2 = image2.shape
    fig = plt.figure(figsize=(10, 10 * (h1 / max(w1, 1)) * 1.0 + 0.6))
    ax1 = fig.add_subplot(2, 2, 1)
    ax2 = fig.add_subplot(2, 2, 2)
    for ax, img, heat, kp in ((ax1, image1, heat1, kp1), (ax2, image2, heat2, kp2)):
        ax.imshow(img, cmap="gray", vmin=0, vmax=1)
        if heat is not None:
            ax.imshow(np.ma.masked_less(heat, 0.05 * float(np.nanmax(heat)) if np.nanmax(heat) > 0 else 0),
                      cmap="jet", alpha=0.45, vmin=0, vmax=max(float(np.nanmax(heat)), 1e-6))
        else:
            ax.plot(kp[:, 0], kp[:, 1], "o", ms=3, mfc="none", mec="yellow", mew=0.7)
        ax.set_axis_off()
    ax1.set_title("image 1: " + ("detection map" if heat1 is not None else f"{len(kp1)} keypoints"), fontsize=9)
    ax2.set_title("image 2: " + ("detection map" if heat2 is not None else f"{len(kp2)} keypoints"), fontsize=9)
    ax3 = fig.add_subplot(2, 1, 2)
    hh = max(h1, h2)
    canvas = np.zeros((hh, w1 + w2), np.float32)
    canvas[:h1, :w1] = image1
    canvas[:h2, w1:] = image2
    ax3.imshow(canvas, cmap="gray", vmin=0, vmax=1)
    if len(matches):
        p1, p2 = kp1[matches[:, 0]], kp2[matches[:, 1]]
        for a, b in zip(p1, p2):
            ax3.plot([a[0], b[0] + w1], [a[1], b[1]], "-", color="lime", lw=0.6, alpha=0.8)
        ax3.plot(p1[:, 0], p1[:, 1], ".", color="lime", ms=2)
        ax3.plot(p2[:, 0] + w1, p2[:, 1], ".", color="lime", ms=2)
    ax3.set_title(f"{len(matches)} {verified_label}", fontsize=9)
    ax3.set_axis_off()
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
