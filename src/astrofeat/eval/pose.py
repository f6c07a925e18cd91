"""Pose of image 2 from matched features with known 3D points in image 1 (sec. V-B).

RANSAC PnP (OpenCV, USAC where available) with a 5 px reprojection threshold, then a pose-only bundle
adjustment of the RANSAC inliers with a pseudo-Huber loss (:func:`bundle_adjust_pose`). Ground truth comes from the same pipeline run on ground-truth pixel
correspondences with a 0.75 px threshold.

Points of image 1 are body-fixed (``xyz`` backplane), so PnP yields image 2's absolute pose in the body
frame: ``X_cam2 = R (X_body - C)`` with ``R = R(q_bc)``, ``t = -R C`` (docs/conventions.md). The
orientation error between two estimates of image 2's pose equals the error of the relative pose,
since image 1's pose is common to both.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from astrofeat.eval.config import PoseConfig
from astrofeat.geometry import rotation_angle_deg


@dataclass
class PoseEstimate:
    """R (3, 3) body -> camera 2; t (3,) with X_cam = R X_body + t; inliers (M,) bool: reprojection error
    under the threshold with the final pose; errors_px (M,) reprojection errors."""

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    errors_px: np.ndarray

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def position(self) -> np.ndarray:
        """Camera centre in the body frame, metres."""
        return -self.R.T @ self.t


def reprojection_errors(R: np.ndarray, t: np.ndarray, K: np.ndarray, points3d: np.ndarray,
                        points2d: np.ndarray) -> np.ndarray:
    """(M,) pixel distances between ``points2d (M, 2)`` and the projections of ``points3d (M, 3)``;
    inf for points behind the camera."""
    p = points3d @ R.T + t
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (p[:, :2] / z[:, None]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        e = np.linalg.norm(uv - points2d, axis=1)
    return np.where(z > 0, e, np.inf)


def _ransac(points3d: np.ndarray, points2d: np.ndarray, K: np.ndarray, threshold: float,
            cfg: PoseConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    import cv2

    obj = np.ascontiguousarray(points3d, np.float64)
    img = np.ascontiguousarray(points2d, np.float64)
    flags = cv2.USAC_MAGSAC if (cfg.usac and hasattr(cv2, "USAC_MAGSAC")) else cv2.SOLVEPNP_AP3P
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=cfg.ransac_iterations,
                                                 reprojectionError=threshold,
                                                 confidence=cfg.ransac_confidence, flags=flags)
    except cv2.error:
        ok = False
    if not ok or inl is None or len(inl) < 4:
        return None
    mask = np.zeros(len(obj), bool)
    mask[np.asarray(inl).ravel()] = True
    return np.asarray(rvec, np.float64).ravel(), np.asarray(tvec, np.float64).ravel(), mask


def pseudo_huber(z: np.ndarray, delta: float) -> np.ndarray:
    """rho(z) = 2 delta^2 (sqrt(1 + z / delta^2) - 1) of squared residuals z: quadratic (z) for small
    residuals, linear in |r| for large ones (scipy's ``soft_l1`` loss with ``f_scale = delta``)."""
    return 2.0 * delta * delta * (np.sqrt(1.0 + z / (delta * delta)) - 1.0)


def _skew(v: np.ndarray) -> np.ndarray:
    """(M, 3) vectors -> (M, 3, 3) cross-product matrices."""
    o = np.zeros(len(v))
    return np.stack([np.stack([o, -v[:, 2], v[:, 1]], -1), np.stack([v[:, 2], o, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], o], -1)], axis=1)


def bundle_adjust_pose(rvec: np.ndarray, tvec: np.ndarray, K: np.ndarray, points3d: np.ndarray,
                       points2d: np.ndarray, loss_scale_px: float = 1.0, iterations: int = 50
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Pose-only bundle adjustment (sec. V-B): minimise ``sum_i rho(|pi(R X_i + t) - x_i|^2)`` over the
    pose with the pseudo-Huber ``rho`` (:func:`pseudo_huber`, delta = ``loss_scale_px``).

    Levenberg-Marquardt on iteratively reweighted normal equations (6 x 6) with the analytic Jacobian
    of the pinhole projection; rotation updates are applied on the left, R <- exp([w]x) R. It reaches
    the same minimum as ``scipy.optimize.least_squares(loss='soft_l1')`` (tests check it) at a small
    fraction of the cost for the 10^4 ground-truth correspondences of every pair.
    Returns the refined ``rvec, tvec`` (OpenCV convention, X_cam = R X + t).
    """
    X = np.asarray(points3d, np.float64)
    x = np.asarray(points2d, np.float64)
    if len(X) < 3:
        return np.asarray(rvec, np.float64), np.asarray(tvec, np.float64)
    centre = X.mean(axis=0)
    Xc = X - centre  # conditioning: X_cam = R Xc + (t + R centre)
    R = Rotation.from_rotvec(np.asarray(rvec, np.float64).ravel()).as_matrix()
    t = np.asarray(tvec, np.float64).ravel() + R @ centre
    f = np.array([K[0, 0], K[1, 1]])
    c = np.array([K[0, 2], K[1, 2]])
    d2 = loss_scale_px ** 2

    def evaluate(R, t):
        pr = Xc @ R.T
        p = pr + t
        z = np.where(np.abs(p[:, 2]) < 1e-12, 1e-12, p[:, 2])
        r = (p[:, :2] / z[:, None]) * f + c - x
        return pr, p, z, r, pseudo_huber((r * r).sum(axis=1), loss_scale_px).sum()

    pr, p, z, r, cost = evaluate(R, t)
    lam = 1e-3
    for _ in range(iterations):
        w = 1.0 / np.sqrt(1.0 + (r * r).sum(axis=1) / d2)  # IRLS weights rho'(|r|^2)
        dproj = np.zeros((len(X), 2, 3))  # d(u, v) / d p
        dproj[:, 0, 0] = f[0] / z
        dproj[:, 0, 2] = -f[0] * p[:, 0] / z ** 2
        dproj[:, 1, 1] = f[1] / z
        dproj[:, 1, 2] = -f[1] * p[:, 1] / z ** 2
        J = np.concatenate([dproj @ -_skew(pr), dproj], axis=2)  # (M, 2, 6): d/dw, d/dt
        A = np.einsum("m,mki,mkj->ij", w, J, J)
        g = np.einsum("m,mki,mk->i", w, J, r)
        improved = False
        for _ in range(10):
            step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
            Rn = Rotation.from_rotvec(step[:3]).as_matrix() @ R
            tn = t + step[3:]
            prn, pn, zn, rn, cn = evaluate(Rn, tn)
            if cn < cost:
                improved = True
                done = (cost - cn) < 1e-12 * max(cost, 1e-30) or np.abs(step).max() < 1e-12
                R, t, pr, p, z, r, cost = Rn, tn, prn, pn, zn, rn, cn
                lam = max(lam / 10, 1e-9)
                break
            lam *= 10
        if not improved or done:
            break
    return Rotation.from_matrix(R).as_rotvec(), t - R @ centre


def estimate_pose(points3d: np.ndarray, points2d: np.ndarray, K: np.ndarray, cfg: PoseConfig | None = None,
                  threshold_px: float | None = None) -> PoseEstimate | None:
    """RANSAC PnP + pose-only BA. points3d (M, 3) body frame, points2d (M, 2) image-2 pixels, K (3, 3).

    ``threshold_px`` defaults to ``cfg.ransac_px``. Returns None when RANSAC finds no pose. Inliers of
    the result are the correspondences with reprojection error under the threshold after BA."""
    cfg = cfg or PoseConfig()
    thr = cfg.ransac_px if threshold_px is None else threshold_px
    X = np.asarray(points3d, np.float64).reshape(-1, 3)
    x = np.asarray(points2d, np.float64).reshape(-1, 2)
    if len(X) != len(x):
        raise ValueError(f"estimate_pose: {len(X)} 3D points for {len(x)} image points")
    ok = np.isfinite(X).all(axis=1) & np.isfinite(x).all(axis=1)
    if ok.sum() < 6:
        return None
    found = _ransac(X[ok], x[ok], K, thr, cfg)
    if found is None:
        return None
    rvec, tvec, inl = found
    rvec, tvec = bundle_adjust_pose(rvec, tvec, K, X[ok][inl], x[ok][inl], cfg.loss_scale_px)
    R = Rotation.from_rotvec(rvec).as_matrix()
    errors = np.full(len(X), np.inf)
    errors[ok] = reprojection_errors(R, tvec, K, X[ok], x[ok])
    return PoseEstimate(R, tvec, errors < thr, errors)


def ground_truth_correspondences(xyz1: np.ndarray, flow: np.ndarray, cfg: PoseConfig | None = None
                                 ) -> tuple[np.ndarray, np.ndarray]:
    """3D-2D ground-truth correspondences from every pixel of image 1 with a surface point and a flow
    value: (n, 3) body-frame points and (n, 2) image-2 pixels. With n > ``gt_max_points`` only every
    k = floor(n / gt_target_points)-th is kept (sec. V-B), leaving at least ``gt_target_points``."""
    cfg = cfg or PoseConfig()
    xyz1 = np.asarray(xyz1)
    flow = np.asarray(flow)
    if xyz1.shape[:2] != flow.shape[:2]:
        raise ValueError(f"ground truth pose: xyz {xyz1.shape} and flow {flow.shape} differ in size")
    ok = np.isfinite(xyz1).all(axis=2) & np.isfinite(flow).all(axis=2)
    X, x = xyz1[ok].astype(np.float64), flow[ok].astype(np.float64)
    n = len(X)
    if n > cfg.gt_max_points:
        k = n // cfg.gt_target_points
        X, x = X[::k], x[::k]
    return X, x


def ground_truth_pose(xyz1: np.ndarray, flow: np.ndarray, K2: np.ndarray, cfg: PoseConfig | None = None
                      ) -> PoseEstimate | None:
    """Image 2's pose from ground-truth correspondences (sec. V-B): RANSAC at ``gt_ransac_px`` + BA."""
    cfg = cfg or PoseConfig()
    X, x = ground_truth_correspondences(xyz1, flow, cfg)
    return estimate_pose(X, x, K2, cfg, threshold_px=cfg.gt_ransac_px)


def sample_points3d(xyz: np.ndarray, kp: np.ndarray) -> np.ndarray:
    """Body-frame points (K, 3) at keypoints ``kp (K, 2)``: bilinear in ``xyz (H, W, 3)`` where all four
    neighbours are surface, else the nearest pixel's point; NaN off the surface."""
    xyz = np.asarray(xyz, np.float64)
    kp = np.asarray(kp, np.float64).reshape(-1, 2)
    h, w = xyz.shape[:2]
    out = np.full((len(kp), 3), np.nan)
    x, y = kp[:, 0], kp[:, 1]
    inside = (x > -0.5) & (x < w - 0.5) & (y > -0.5) & (y < h - 0.5)
    xi = np.clip(np.floor(x + 0.5), 0, w - 1).astype(int)
    yi = np.clip(np.floor(y + 0.5), 0, h - 1).astype(int)
    out[inside] = xyz[yi[inside], xi[inside]]
    x0 = np.clip(np.floor(x), 0, max(w - 2, 0)).astype(int)
    y0 = np.clip(np.floor(y), 0, max(h - 2, 0)).astype(int)
    fx, fy = np.clip(x - x0, 0, 1)[:, None], np.clip(y - y0, 0, 1)[:, None]
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    bil = ((1 - fx) * (1 - fy) * xyz[y0, x0] + fx * (1 - fy) * xyz[y0, x1]
           + (1 - fx) * fy * xyz[y1, x0] + fx * fy * xyz[y1, x1])
    use = inside & np.isfinite(bil).all(axis=1)
    out[use] = bil[use]
    return out


@dataclass
class PoseResult:
    """Outcome of one pair's pose estimation (sec. V-B)."""

    status: str  # 'ok' or 'failed'
    n_inliers: int
    orientation_error_deg: float  # NaN when no pose was found
    position_error_rel: float  # |C_est - C_gt| / |C_gt| (camera distance to the body origin)
    estimate: PoseEstimate | None = None


def evaluate_pose(kp1: np.ndarray, kp2: np.ndarray, matches: np.ndarray, xyz1: np.ndarray, K2: np.ndarray,
                  gt: PoseEstimate, cfg: PoseConfig | None = None) -> PoseResult:
    """Pose from matches and its error against the ground-truth pose ``gt``. Failure: fewer than
    ``min_inliers`` matches under ``ransac_px`` after BA, or orientation error over
    ``max_orientation_error_deg``."""
    cfg = cfg or PoseConfig()
    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    X = sample_points3d(xyz1, np.asarray(kp1)[matches[:, 0]]) if len(matches) else np.zeros((0, 3))
    x = np.asarray(kp2, np.float64)[matches[:, 1]] if len(matches) else np.zeros((0, 2))
    est = estimate_pose(X, x, K2, cfg) if np.isfinite(X).all(axis=1).sum() >= cfg.min_inliers else None
    if est is None:
        return PoseResult("failed", 0, math.nan, math.nan, None)
    err = rotation_angle_deg(est.R, gt.R)
    cg = gt.position
    pos_err = float(np.linalg.norm(est.position - cg) / max(np.linalg.norm(cg), 1e-12))
    failed = est.n_inliers < cfg.min_inliers or not (err <= cfg.max_orientation_error_deg)
    return PoseResult("failed" if failed else "ok", est.n_inliers, err, pos_err, est)
