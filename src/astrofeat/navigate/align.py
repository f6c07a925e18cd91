"""Similarity alignment of trajectories and the errors measured after it.

Umeyama (1991), *Least-squares estimation of transformation parameters between two point patterns*:
for points ``x_i`` (estimate) and ``y_i`` (truth), ``i = 1..n``, the similarity minimising
``sum |y_i - (c R x_i + t)|^2`` is, with means ``mu_x, mu_y``, variance ``sigma_x^2 = 1/n sum |x_i - mu_x|^2``
and covariance ``S_xy = 1/n sum (y_i - mu_y)(x_i - mu_x)^T = U D V^T`` (SVD):

    R = U W V^T,  W = diag(1, 1, det(U) det(V))       (eq. 40-43)
    c = tr(D W) / sigma_x^2                           (eq. 42)
    t = mu_y - c R mu_x                               (eq. 41)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Similarity:
    """``y = scale R x + t``: R (3, 3), t (3,)."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Points ``(N, 3)`` -> ``(N, 3)``."""
        return self.scale * np.asarray(x, np.float64) @ self.R.T + self.t


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool = True) -> Similarity:
    """The least-squares similarity taking ``x (N, 3)`` onto ``y (N, 3)`` (module docstring).

    Needs N >= 3 points not all on one line (else a ``ValueError`` saying so); ``with_scale=False``
    gives the rigid motion (c = 1)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"umeyama: expected two (N, 3) arrays of the same shape, got {x.shape} and {y.shape}")
    n = len(x)
    if n < 3:
        raise ValueError(f"umeyama: a similarity needs at least 3 points, got {n}")
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    var_x = (xc * xc).sum() / n
    cov = yc.T @ xc / n
    U, D, Vt = np.linalg.svd(cov)
    if var_x <= 0 or D[1] <= 1e-12 * max(D[0], 1e-300):
        raise ValueError("umeyama: the points are (nearly) collinear; the rotation is not determined")
    W = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        W[2, 2] = -1.0
    R = U @ W @ Vt
    c = float(np.trace(np.diag(D) @ W) / var_x) if with_scale else 1.0
    return Similarity(c, R, my - c * R @ mx)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle(s) of ``R (..., 3, 3)`` in degrees: ``acos((tr R - 1) / 2)``."""
    tr = np.trace(np.asarray(R), axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))
