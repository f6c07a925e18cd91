"""What ``astrofeat navigate`` writes about its methods: the summary table (``summary.md``, the columns
of docs/navigation.md), the trajectory plot (``trajectory.png``) and the HTML report (``report.html``).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

SUMMARY_COLUMNS = (
    "method", "frames", "frames_used", "vo_registered_pct", "vo_ate_pct", "vo_rot_median_deg", "vo_rot_p85_deg",
    "vo_rpe_rot_median_deg", "vo_rpe_trans_median_pct", "vo_lost", "vo_reinit", "vo_keyframes", "vo_track_median",
    "sfm_registered_pct", "sfm_ate_pct", "sfm_rot_median_deg", "sfm_rot_p85_deg", "sfm_reprojection_px",
    "sfm_points", "sfm_surface_median_pct", "sfm_track_median", "features_ms", "vo_ms",
)


def markdown_table(rows: list[dict]) -> str:
    """The summary rows as a Markdown table (the columns of docs/navigation.md)."""
    cols = [("method", "method"), ("frames_used", "frames used"), ("vo_registered_pct", "VO reg. %"),
            ("vo_ate_pct", "VO ATE %"), ("vo_rot_median_deg", "VO rot. med. deg"), ("vo_rot_p85_deg", "VO rot. p85 deg"),
            ("vo_rpe_trans_median_pct", "VO RPE %"), ("vo_lost", "lost"), ("vo_reinit", "reinit"),
            ("sfm_registered_pct", "SfM reg. %"), ("sfm_ate_pct", "SfM ATE %"), ("sfm_rot_median_deg", "SfM rot. med. deg"),
            ("sfm_reprojection_px", "reproj. px"), ("sfm_points", "points"), ("sfm_surface_median_pct", "surface dist. % R"),
            ("sfm_track_median", "track med."), ("features_ms", "features ms"), ("vo_ms", "VO ms")]

    def cell(v):
        if isinstance(v, float):
            return "–" if not math.isfinite(v) else f"{v:.3g}"
        return str(v)

    head = "| " + " | ".join(c[1] for c in cols) + " |\n|" + "---|" * len(cols) + "\n"
    return head + "".join("| " + " | ".join(cell(r.get(k, "")) for k, _ in cols) + " |\n" for r in rows)


def plot_trajectories(path: Path, results: list[dict]) -> None:
    """Truth and every method's aligned trajectories, top (x-y) and side (x-z) views in body radii-free
    metres (VO solid, SfM dashed, one colour per method), and the VO position error along the sequence."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(16, 5))
    truth = results[0]["_tracks"]["truth"]
    colours = {r["method"]: f"C{k % 10}" for k, r in enumerate(results)}  # one colour per method in every panel
    for a, (i, j, lab) in zip(ax[:2], ((0, 1, "x-y"), (0, 2, "x-z"))):
        a.plot(truth[:, i], truth[:, j], "k-", lw=2.5, label="truth")
        for r in results:
            for kind, style in (("vo", "-"), ("sfm", "--")):
                c = r["_tracks"].get(kind)
                if c is not None and np.isfinite(c).any():
                    a.plot(c[:, i], c[:, j], style, color=colours[r["method"]], lw=1.2,
                           label=f"{r['method']} {kind.upper()}")
        a.set_title(f"camera centres, body frame ({lab}), m")
        a.set_aspect("equal", adjustable="datalim")
    for r in results:
        c = r["_tracks"]["vo"]
        e = 100 * np.linalg.norm(c - truth, axis=1) / np.mean(np.linalg.norm(truth, axis=1))
        ax[2].plot(e, color=colours[r["method"]], label=r["method"])
    ax[2].set_xlabel("frame")
    ax[2].set_ylabel("VO position error, % of mean range")
    ax[2].set_yscale("log")
    ax[0].legend(fontsize=7, loc="best")
    ax[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(path: Path, sequence: str, rows: list[dict], plot: Path, problems: dict[str, str]) -> None:
    """A self-contained HTML page: the summary table, the trajectory plot (base64) and each method's
    unusable frames (the navigation section beside ``astrofeat evaluate``'s report)."""
    import base64
    import html

    from astrofeat.io import atomic_write_text

    cols = list(SUMMARY_COLUMNS)

    def cell(v):
        return "–" if isinstance(v, float) and not math.isfinite(v) else (f"{v:.3g}" if isinstance(v, float) else str(v))

    table = "<table><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in cols) + "</tr>" + "".join(
        "<tr>" + "".join(f"<td>{html.escape(cell(r.get(c, '')))}</td>" for c in cols) + "</tr>" for r in rows) + "</table>"
    img = base64.b64encode(plot.read_bytes()).decode() if plot.is_file() else ""
    probs = "".join(f"<h3>{html.escape(m)}</h3><pre>{html.escape(t) or 'none'}</pre>" for m, t in problems.items())
    atomic_write_text(path, f"""<!doctype html><meta charset="utf-8"><title>navigation: {html.escape(sequence)}</title>
<style>body{{font-family:sans-serif;margin:2em}} table{{border-collapse:collapse;font-size:12px}}
td,th{{border:1px solid #ccc;padding:3px 6px;text-align:right}}</style>
<h1>Navigation along {html.escape(sequence)}</h1>
<p>Visual odometry and structure from motion per method; definitions in docs/navigation.md.</p>
<h2>Summary</h2>{table}
<h2>Trajectories</h2><img style="max-width:100%" src="data:image/png;base64,{img}">
<h2>Frames not used</h2>{probs}
""")
