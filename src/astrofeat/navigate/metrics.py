"""Trajectory metrics against the true poses (issue 15).

Estimated poses are world -> camera ``(R_i, t_i)`` in an arbitrary world frame and scale; the truth is
body -> camera ``(R*_i, C*_i)`` (docs/conventions.md). The Sim(3) ``y = c R_a x + t_a`` that best maps
the estimated centres ``C_i = -R_i^T t_i`` onto ``C*_i`` (:func:`astrofeat.navigate.align.umeyama`) puts
both in the body frame; then, over the registered frames:

- ATE (absolute trajectory error): ``sqrt(mean |c R_a C_i + t_a - C*_i|^2) / mean |C*_i|`` in %;
  ``mean |C*_i|`` is the mean range to the body's centre.
- rotation error: ``angle(R_i A^T, R*_i)`` in degrees (median and 85th percentile), with the world's
  rotation ``A`` fitted to the orientations themselves: the chordal mean ``A = proj_SO(3)(sum R*_i^T R_i)``
  (SVD). Camera centres on a short arc pin ``R_a`` down only loosely, and its error would show as a
  rotation error of every frame.
- RPE (relative pose error) of frame j against the previous registered frame i: rotation
  ``angle(R_j R_i^T, R*_j R*_i^T)`` and translation ``|c R_a (C_j - C_i) - (C*_j - C*_i)| / mean range`` in %.

When the centres lie (nearly) on a line the rotation about it is not determined by them; the
alignment then (and always for the SfM point cloud, :func:`align_poses`) also matches one point on each boresight at the mean range (``C + r b``, ``b`` the
boresight in the world frame, scaled by the centres' own fit for the estimate).
"""
from __future__ import annotations

import math

import numpy as np

from astrofeat.navigate.align import Similarity, rotation_angle_deg, umeyama


def align_trajectory(C_est: np.ndarray, R_est: np.ndarray, C_true: np.ndarray, R_true: np.ndarray) -> Similarity:
    """Sim(3) of the estimated centres ``(N, 3)`` onto the true ones (module docstring); ``R_est, R_true
    (N, 3, 3)`` world/body -> camera are used only when the centres are collinear."""
    try:
        return umeyama(C_est, C_true)
    except ValueError:
        return align_poses(C_est, R_est, C_true, R_true)


def align_poses(C_est: np.ndarray, R_est: np.ndarray, C_true: np.ndarray, R_true: np.ndarray) -> Similarity:
    """Sim(3) of the estimated poses onto the true ones: Umeyama on the centres ``(N, 3)`` and one point
    on each boresight at the mean range (``C + r b``; the estimate's ``r`` divided by the scale of
    the centres' own Umeyama fit, or of their spreads when collinear). Unlike the centres alone, this
    pins the rotation down on a short arc, so it is the alignment used to put a point cloud into the body frame."""
    r = float(np.mean(np.linalg.norm(C_true, axis=1)))
    try:
        spread = umeyama(C_est, C_true).scale
    except ValueError:  # collinear centres: the scale from their spreads
        spread = np.linalg.norm(C_true - C_true.mean(0), axis=1).mean() / max(
            np.linalg.norm(C_est - C_est.mean(0), axis=1).mean(), 1e-300)
    b_est, b_true = R_est[:, 2, :], R_true[:, 2, :]  # boresight = third row of world -> camera
    x = np.concatenate([C_est, C_est + (r / max(spread, 1e-300)) * b_est])
    y = np.concatenate([C_true, C_true + r * b_true])
    return umeyama(x, y)


def rotation_mean(Rs: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of rotations ``Rs (N, 3, 3)``: the rotation nearest ``sum_i R_i`` in the Frobenius
    norm, ``U diag(1, 1, det(U V^T)) V^T`` from the SVD ``sum_i R_i = U S V^T``."""
    U, _, Vt = np.linalg.svd(np.asarray(Rs).sum(axis=0))
    W = np.eye(3)
    W[2, 2] = np.sign(np.linalg.det(U @ Vt))
    return U @ W @ Vt


def trajectory_errors(R_est: list, t_est: list, R_true: np.ndarray, C_true: np.ndarray) -> dict:
    """Per-frame and summary errors of an estimated trajectory.

    ``R_est, t_est``: per frame (3, 3) and (3,) world -> camera, or None where not registered;
    ``R_true (N, 3, 3)``, ``C_true (N, 3)``. Returns ``ate_pct`` (NaN with fewer than 3 registered
    frames), ``rot_median_deg``, ``rot_p85_deg``, ``rpe_rot_median_deg``, ``rpe_trans_median_pct`` and per
    frame ``position_error_pct``, ``rotation_error_deg``, ``rpe_rot_deg``, ``rpe_trans_pct`` (N,) (NaN
    where unregistered), plus the ``alignment`` (a :class:`Similarity` or None) and ``aligned_centres``
    (N, 3)."""
    n = len(R_est)
    C_true = np.asarray(C_true, np.float64)
    R_true = np.asarray(R_true, np.float64)
    idx = [i for i in range(n) if R_est[i] is not None]
    mean_range = float(np.mean(np.linalg.norm(C_true, axis=1)))
    nan = np.full(n, np.nan)
    out = {"position_error_pct": nan.copy(), "rotation_error_deg": nan.copy(), "rpe_rot_deg": nan.copy(),
           "rpe_trans_pct": nan.copy(), "aligned_centres": np.full((n, 3), np.nan), "alignment": None,
           "mean_range_m": mean_range, "ate_pct": math.nan, "rot_median_deg": math.nan, "rot_p85_deg": math.nan,
           "rpe_rot_median_deg": math.nan, "rpe_trans_median_pct": math.nan}
    if len(idx) < 3:
        return out
    Re = np.stack([R_est[i] for i in idx])
    Ce = np.stack([-R_est[i].T @ t_est[i] for i in idx])
    try:
        sim = align_trajectory(Ce, Re, C_true[idx], R_true[idx])
    except ValueError:
        return out
    out["alignment"] = sim
    Ca = sim.apply(Ce)
    out["aligned_centres"][idx] = Ca
    perr = np.linalg.norm(Ca - C_true[idx], axis=1)
    out["position_error_pct"][idx] = 100.0 * perr / mean_range
    A = rotation_mean(np.transpose(R_true[idx], (0, 2, 1)) @ Re)
    rerr = rotation_angle_deg(np.einsum("nij,kj->nik", Re, A) @ np.transpose(R_true[idx], (0, 2, 1)))
    out["rotation_error_deg"][idx] = rerr
    for a, b in zip(idx, idx[1:]):
        dR_e = R_est[b] @ R_est[a].T
        dR_t = R_true[b] @ R_true[a].T
        out["rpe_rot_deg"][b] = float(rotation_angle_deg(dR_e @ dR_t.T))
        d_e = out["aligned_centres"][b] - out["aligned_centres"][a]
        d_t = C_true[b] - C_true[a]
        out["rpe_trans_pct"][b] = 100.0 * float(np.linalg.norm(d_e - d_t)) / mean_range
    out["ate_pct"] = 100.0 * float(np.sqrt(np.mean(perr ** 2))) / mean_range
    out["rot_median_deg"] = float(np.median(rerr))
    out["rot_p85_deg"] = float(np.percentile(rerr, 85))
    rr, rt = out["rpe_rot_deg"], out["rpe_trans_pct"]
    if np.isfinite(rr).any():
        out["rpe_rot_median_deg"] = float(np.nanmedian(rr))
        out["rpe_trans_median_pct"] = float(np.nanmedian(rt))
    return out


def track_lengths(n_features: list[int], links: list[tuple[int, int, np.ndarray]]) -> np.ndarray:
    """Lengths (number of frames) of the feature tracks formed by chaining matches.

    ``n_features[i]``: features in frame i; ``links``: ``(i, j, m)`` with ``m (M, 2)`` matched indices
    of frame i's and frame j's features. Union-find over (frame, feature); a track holding two
    features of one frame is still counted by its distinct frames. Returns the lengths (>= 2) of all
    tracks, ``(T,)`` int."""
    offs = np.concatenate([[0], np.cumsum(n_features)]).astype(np.int64)
    parent = np.arange(int(offs[-1]), dtype=np.int64)

    def find(a):
        root = a
        while parent[root] != root:
            root = parent[root]
        while parent[a] != root:
            parent[a], a = root, parent[a]
        return root

    for i, j, m in links:
        for a, b in np.asarray(m, np.int64).reshape(-1, 2):
            ra, rb = find(offs[i] + a), find(offs[j] + b)
            if ra != rb:
                parent[rb] = ra
    frame_of = np.repeat(np.arange(len(n_features)), n_features)
    roots = np.array([find(k) for k in range(len(parent))], np.int64)
    pairs = np.unique(np.stack([roots, frame_of], 1), axis=0) if len(roots) else np.zeros((0, 2), np.int64)
    _, counts = np.unique(pairs[:, 0], return_counts=True)
    return counts[counts >= 2]


def summarise_tracks(lengths: np.ndarray) -> dict:
    """Median, 90th percentile and maximum of track lengths, and their histogram ``{length: count}``."""
    lengths = np.asarray(lengths)
    if len(lengths) == 0:
        return {"tracks": 0, "track_median": math.nan, "track_p90": math.nan, "track_max": 0, "histogram": {}}
    vals, counts = np.unique(lengths, return_counts=True)
    return {"tracks": int(len(lengths)), "track_median": float(np.median(lengths)),
            "track_p90": float(np.percentile(lengths, 90)), "track_max": int(lengths.max()),
            "histogram": {int(v): int(c) for v, c in zip(vals, counts)}}
