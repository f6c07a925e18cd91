"""Matching metrics of sec. III-D: M-Score, MMA, mAP, localisation error, feature density; easy/hard
subsets of sec. V-B; aggregation over pairs. Exact definitions: docs/evaluation.md.

Ground truth is the pair's flow ``(H1, W1, 2)``: for each pixel of image 1 its position in image 2,
NaN where it has none. A feature of image 1 at ``(x, y)`` takes the flow of its nearest pixel.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from astrofeat.dataset.format import hard_light
from astrofeat.eval.config import SubsetConfig

_BLOCK = 1 << 22


def ground_truth_positions(kp1: np.ndarray, flow: np.ndarray, size2: tuple[int, int]) -> np.ndarray:
    """Ground-truth image-2 positions ``(K1, 2)`` of image-1 keypoints ``kp1 (K1, 2)``; NaN rows where
    the keypoint's nearest pixel has no correspondence or it falls outside image 2 (``size2 = (W2, H2)``)."""
    kp1 = np.asarray(kp1, np.float64).reshape(-1, 2)
    flow = np.asarray(flow)
    h1, w1 = flow.shape[:2]
    out = np.full((len(kp1), 2), np.nan)
    # nearest pixel, halves rounded up (rint would round them to even)
    px, py = np.floor(kp1[:, 0] + 0.5).astype(np.int64), np.floor(kp1[:, 1] + 0.5).astype(np.int64)
    inside = (px >= 0) & (px < w1) & (py >= 0) & (py < h1)
    out[inside] = flow[py[inside], px[inside]]
    w2, h2 = size2
    ok = np.isfinite(out).all(axis=1)
    ok &= (out[:, 0] >= -0.5) & (out[:, 0] <= w2 - 0.5) & (out[:, 1] >= -0.5) & (out[:, 1] <= h2 - 0.5)
    out[~ok] = np.nan
    return out


def average_precision(distances: np.ndarray, positives: np.ndarray) -> np.ndarray:
    """Standard average precision of each query (Balntas et al. [56]).

    distances (Q, K2): descriptor distance from each query to every candidate; positives (Q, K2) bool.
    Candidates are ranked by ascending distance (ties: lower index first); with rank r = 1..K2,
    ``AP = (1 / |P|) * sum over positive ranks r of precision@r``, precision@r = positives in the
    first r / r. NaN for a query without positives.
    """
    distances = np.asarray(distances, np.float64)
    positives = np.asarray(positives, bool)
    if distances.shape != positives.shape or distances.ndim != 2:
        raise ValueError(f"average_precision: distances {distances.shape} and positives {positives.shape} "
                         "must be (Q, K2) of one shape")
    order = np.argsort(distances, axis=1, kind="stable")
    lab = np.take_along_axis(positives, order, axis=1)
    hits = np.cumsum(lab, axis=1)
    ranks = np.arange(1, lab.shape[1] + 1)
    n_pos = lab.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n_pos > 0, (lab * hits / ranks).sum(axis=1) / n_pos, np.nan)


@dataclass
class MatchMetrics:
    """Per-pair matching metrics; counts refer to the image-1 -> image-2 direction (sec. III-D)."""

    n_features1: int
    n_features2: int
    n_possible: int  # image-1 features with a ground-truth correspondence
    n_matches: int  # proposed matches (mutual nearest neighbours)
    n_matches_possible: int  # proposed matches whose image-1 feature has a correspondence
    n_correct: int  # of those, image-2 feature within correct_px of the ground truth
    m_score: float  # n_correct / n_possible (0 when n_possible = 0)
    mma: float  # n_correct / n_matches_possible (NaN when 0)
    map: float  # mean AP over queries with at least one positive (NaN when none)
    le_px: float  # mean distance of correct matches to the ground truth (NaN when none)
    feature_density: float  # image-1 features with a correspondence per 100 x 100 px of co-visible area
    n_covisible_px: int

    def as_dict(self) -> dict:
        return asdict(self)


def match_metrics(kp1: np.ndarray, kp2: np.ndarray, desc1: np.ndarray, desc2: np.ndarray,
                  matches: np.ndarray, flow: np.ndarray, size2: tuple[int, int], correct_px: float = 5.0,
                  metric: str = "l2") -> MatchMetrics:
    """Metrics of one pair. kp1 (K1, 2), kp2 (K2, 2), desc1 (K1, D), desc2 (K2, D), matches (M, 2),
    flow (H1, W1, 2), size2 = (W2, H2). ``metric``: descriptor metric for mAP ranking ('l2' or
    'hamming', see :mod:`astrofeat.extract.match`)."""
    kp1 = np.asarray(kp1, np.float64).reshape(-1, 2)
    kp2 = np.asarray(kp2, np.float64).reshape(-1, 2)
    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    gt = ground_truth_positions(kp1, flow, size2)
    possible = np.isfinite(gt[:, 0])
    n_possible = int(possible.sum())
    judged = matches[possible[matches[:, 0]]] if len(matches) else matches
    err = np.linalg.norm(kp2[judged[:, 1]] - gt[judged[:, 0]], axis=1) if len(judged) else np.zeros(0)
    correct = err <= correct_px
    n_correct = int(correct.sum())
    n_cov = int(np.isfinite(np.asarray(flow)).all(axis=2).sum())
    return MatchMetrics(
        n_features1=len(kp1), n_features2=len(kp2), n_possible=n_possible, n_matches=len(matches),
        n_matches_possible=len(judged), n_correct=n_correct,
        m_score=n_correct / n_possible if n_possible else 0.0,
        mma=n_correct / len(judged) if len(judged) else math.nan,
        map=mean_average_precision(desc1, desc2, kp2, gt, correct_px, metric),
        le_px=float(err[correct].mean()) if n_correct else math.nan,
        feature_density=1e4 * n_possible / n_cov if n_cov else math.nan,
        n_covisible_px=n_cov,
    )


def mean_average_precision(desc1: np.ndarray, desc2: np.ndarray, kp2: np.ndarray, gt: np.ndarray,
                           correct_px: float = 5.0, metric: str = "l2") -> float:
    """mAP of descriptor ranking: each image-1 feature with a ground-truth position ``gt`` (K1, 2) and at
    least one image-2 keypoint within ``correct_px`` of it is a query; it ranks all K2 image-2
    features by descriptor distance and its positives are the keypoints within ``correct_px``."""
    desc1 = np.asarray(desc1, np.float32)
    desc2 = np.asarray(desc2, np.float32)
    kp2 = np.asarray(kp2, np.float64).reshape(-1, 2)
    q = np.nonzero(np.isfinite(gt[:, 0]))[0]
    if len(q) == 0 or len(kp2) == 0:
        return math.nan
    aps = []
    n2 = np.einsum("ij,ij->i", desc2, desc2)
    rows = max(1, _BLOCK // len(kp2))
    for c in range(0, len(q), rows):
        qi = q[c:c + rows]
        pos = ((gt[qi, None, :] - kp2[None, :, :]) ** 2).sum(axis=2) <= correct_px ** 2
        has = pos.any(axis=1)
        if not has.any():
            continue
        qi, pos = qi[has], pos[has]
        d1 = desc1[qi]
        sq = np.einsum("ij,ij->i", d1, d1)[:, None] + n2[None, :] - 2.0 * (d1 @ desc2.T)
        sq = np.maximum(sq, 0.0)
        if metric == "hamming":
            sq = np.rint(sq)
        aps.append(average_precision(sq, pos))  # ranking by squared distance = ranking by distance
    return float(np.concatenate(aps).mean()) if aps else math.nan


# --- subsets (sec. V-B) ---------------------------------------------------------------------------

def subset_rule(pairs: list, cfg: SubsetConfig, listed: dict | None = None) -> str:
    """Resolve ``cfg.rule`` for a dataset: 'auto' -> 'light' when any pair changes the Sun
    (finite, non-zero alpha or beta), else 'view' when view changes are known, else 'listed'
    when the dataset lists subsets, else 'all'."""
    rule = cfg.rule
    if rule not in ("auto", "view", "light", "light3", "listed", "all"):
        raise ValueError(f"subsets.rule must be auto, view, light, light3, listed or all, got {rule!r}")
    if rule != "auto":
        return rule
    light = [(p.light_alpha_deg, p.light_beta_deg) for p in pairs]
    if any(math.isfinite(a) and math.isfinite(b) and (a != 0 or b != 0) for a, b in light):
        return "light"
    if any(math.isfinite(p.view_change_deg) for p in pairs):
        return "view"
    return "listed" if listed else "all"


def pair_subset(pair, rule: str, cfg: SubsetConfig, listed: dict | None = None) -> str:
    """'easy' or 'hard' for one pair under ``rule`` (sec. V-B): view: |phi| < 15 deg; light:
    |alpha| < 20 and |beta| < 30 deg; light3: 'same' (the Sun unchanged, alpha = beta = 0), else light's
    easy/hard; listed: the dataset's own label; 'unknown' where the value is NaN."""
    if rule == "view":
        v = pair.view_change_deg
        return "unknown" if not math.isfinite(v) else ("easy" if abs(v) < cfg.view_easy_deg else "hard")
    if rule in ("light", "light3"):
        a, b = pair.light_alpha_deg, pair.light_beta_deg
        if not (math.isfinite(a) and math.isfinite(b)):
            return "unknown"
        if rule == "light3" and abs(a) < 1e-6 and abs(b) < 1e-6:
            return "same"
        return "hard" if hard_light(a, b, cfg.light_alpha_easy_deg, cfg.light_beta_easy_deg) else "easy"
    if rule == "listed":
        return str((listed or {}).get(pair.name, "all"))
    return "all"


# --- aggregation ----------------------------------------------------------------------------------

def percentile_with_failures(errors: np.ndarray, failed: np.ndarray, q: float) -> float:
    """The q-th percentile (linear interpolation) of ``errors`` with every failure taken as infinitely
    large (sec. V-B); inf when the percentile falls among the failures, NaN for no pairs."""
    e = np.where(np.asarray(failed, bool), np.inf, np.asarray(errors, np.float64))
    e = e[~np.isnan(e)]
    if len(e) == 0:
        return math.nan
    e = np.sort(e)
    pos = q / 100.0 * (len(e) - 1)
    lo, hi = int(math.floor(pos)), int(math.ceil(pos))
    if math.isinf(e[hi]):
        return math.inf
    return float(e[lo] + (e[hi] - e[lo]) * (pos - lo))


def aggregate(rows: list[dict]) -> dict:
    """Summary of per-pair rows (run.py's CSV rows) of one method and subset: means over pairs of the
    matching metrics (NaN entries ignored), pose failure rate and orientation-error percentiles over
    the pairs whose pose was evaluated (failures = infinitely large error)."""
    ok = [r for r in rows if not r.get("error")]

    def mean(key: str) -> float:
        v = np.array([r[key] for r in ok], np.float64)
        v = v[np.isfinite(v)]
        return float(v.mean()) if len(v) else math.nan

    pose = [r for r in ok if r.get("pose_status") in ("ok", "failed")]
    failed = np.array([r["pose_status"] == "failed" for r in pose], bool)
    err = np.array([r["orientation_error_deg"] for r in pose], np.float64)
    return {
        "pairs": len(rows), "bad_input": len(rows) - len(ok),
        "m_score": mean("m_score"), "mma": mean("mma"), "map": mean("map"), "le_px": mean("le_px"),
        "feature_density": mean("feature_density"),
        "pose_pairs": len(pose), "pose_skipped": sum(r.get("pose_status") not in ("ok", "failed") for r in ok),
        "fail_rate": float(failed.mean()) if len(pose) else math.nan,
        "orientation_p50_deg": percentile_with_failures(err, failed, 50),
        "orientation_p85_deg": percentile_with_failures(err, failed, 85),
    }
