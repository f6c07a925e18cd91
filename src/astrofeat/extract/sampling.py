"""Descriptor sampling at keypoints (sec. III-D): bilinear reads of a stride-s descriptor map, L2-normalised.

The one place the pixel-centre convention of sparse sampling lives; :mod:`astrofeat.extract.detect`, the ONNX cell
graph (:mod:`astrofeat.extract.onnx_head`) and the stride-4 decoder's keypoint path (:mod:`astrofeat.extract.fine`)
all read it. Nothing here imports torch.
"""
from __future__ import annotations

import numpy as np


def bilinear_cells(xy: np.ndarray, stride: int, hs: int, ws: int) -> tuple[np.ndarray, ...]:
    """The four cells and weights of bilinear sampling at level pixels ``xy (n, 2)`` on an ``hs x ws``
    stride-``stride`` map: ``u0, v0, u1, v1 (n,) int64`` and ``fu, fv (n,) float64`` (weight of u1, v1).

    Pixel-centre convention: cell k of a stride-s map covers pixels s*k .. s*k + s - 1, so its centre
    is at pixel s*k + (s - 1)/2 and pixel x sits at map coordinate (x + 0.5)/s - 0.5, clamped to the map.
    """
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    u = np.clip((xy[:, 0] + 0.5) / stride - 0.5, 0, ws - 1)
    v = np.clip((xy[:, 1] + 0.5) / stride - 0.5, 0, hs - 1)
    u0 = np.minimum(np.floor(u).astype(np.int64), max(ws - 2, 0))
    v0 = np.minimum(np.floor(v).astype(np.int64), max(hs - 2, 0))
    u1, v1 = np.minimum(u0 + 1, ws - 1), np.minimum(v0 + 1, hs - 1)
    return u0, v0, u1, v1, u - u0, v - v0


def sample_descriptors(des: np.ndarray, xy: np.ndarray, stride: int) -> np.ndarray:
    """Descriptors at level pixels ``xy (n, 2)`` sampled bilinearly (:func:`bilinear_cells`) from
    ``des (D, H/s, W/s)``, L2-normalised rows ``(n, D)`` float32."""
    des = np.asarray(des, np.float32)
    if des.ndim != 3:
        raise ValueError(f"sample_descriptors: des must be (D, h, w), got {des.shape}")
    d, hs, ws = des.shape
    if np.size(xy) == 0:
        return np.zeros((0, d), np.float32)
    u0, v0, u1, v1, fu, fv = bilinear_cells(xy, stride, hs, ws)
    # one gather per corner from the (D, h*w) map: every row is contiguous, so each gather stays in cache
    cells = des.reshape(d, hs * ws)
    return interpolate_corners(*(cells.take(i, axis=1).T for i in (v0 * ws + u0, v0 * ws + u1, v1 * ws + u0,
                                                                    v1 * ws + u1)), fu, fv)


def interpolate_corners(d00: np.ndarray, d01: np.ndarray, d10: np.ndarray, d11: np.ndarray, fu: np.ndarray,
                        fv: np.ndarray) -> np.ndarray:
    """Bilinear blend of the corner descriptors ``(n, D)`` (d01 is at u1, d10 at v1) with weights ``fu, fv
    (n,)``, L2-normalised rows ``(n, D)`` float32."""
    fu, fv = fu[:, None], fv[:, None]
    out = np.ascontiguousarray((1 - fu) * (1 - fv) * d00 + fu * (1 - fv) * d01 + (1 - fu) * fv * d10 + fu * fv * d11)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return (out / np.maximum(norm, 1e-12)).astype(np.float32)
