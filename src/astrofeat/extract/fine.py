"""The stride-4 decoder's descriptors at the keypoints only, in numpy, for both back ends (LAFE with
``model.config.fine``; :class:`~astrofeat.models.lafe.FineDecoder`).

    des = normalise( up2(des_8) + W h + b ),   des_8 (D, H/8, W/8), h (E, H/4, W/4)

Bilinear sampling at N keypoints reads at most 4N pixels of that stride-4 map, each a blend of 4 stride-8 pixels of
``des_8`` plus one column of ``W h``: computing those instead of the dense map (128 channels at H/4, the largest tensor
of the network) is what makes the decoder affordable (session 23: 1.6-2.3x the stride-8 network's time with the dense
map in ONNX Runtime, 1.3-1.6x without; torch: 84 against 46 ms per 512² image with it, 58 against 52 without). The torch path
(:class:`~astrofeat.extract.detect.DenseExtractor`, ``LAFE.forward(sparse=True)``) and the ONNX Runtime path
(:mod:`astrofeat.extract.onnx_fine`) both end here. Nothing here imports torch.
"""
from __future__ import annotations

import numpy as np

from astrofeat.extract.sampling import bilinear_cells, interpolate_corners


def upsample_taps(index: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The two stride-8 indices and the weight of the second that a 2x bilinear upsampling (half-pixel
    centres, clamped; ``F.interpolate(..., align_corners=False)``, ONNX ``Resize`` half_pixel) blends at
    stride-4 ``index (K,)`` of a map ``size`` long: ``i0, i1 (K,) int64``, ``lam (K,) float32``."""
    src = np.maximum((index + 0.5) / 2.0 - 0.5, 0.0)
    i0 = np.minimum(np.floor(src).astype(np.int64), size - 1)
    return i0, np.minimum(i0 + 1, size - 1), (src - i0).astype(np.float32)


def fine_descriptors(coarse: np.ndarray, hidden: np.ndarray, weight: np.ndarray, bias: np.ndarray, eps: float,
                     xy: np.ndarray) -> np.ndarray:
    """Descriptors ``(n, D)`` float32 at level pixels ``xy (n, 2)``: the decoder's map ``normalise(up2(coarse)
    + weight @ hidden + bias)`` on the stride-4 pixels bilinear sampling reads
    (:func:`~astrofeat.extract.detect.bilinear_cells`), blended there and normalised as
    :func:`~astrofeat.extract.detect.sample_descriptors` does on the dense map.

    coarse: ``des_8 (H/8, W/8, D)`` before the residual (the filter already applied); hidden: ``h (H/4, W/4, E)``;
    both channels-last, so that every gather reads whole rows.
    """
    h8, w8, d = coarse.shape
    h4, w4, e = hidden.shape
    if (h4, w4) != (2 * h8, 2 * w8) or weight.shape != (d, e):
        raise ValueError(f"fine_descriptors: des_8 {coarse.shape}, h {hidden.shape} (channels-last) and W "
                         f"{weight.shape} do not fit a 2x decoder")
    if len(xy) == 0:
        return np.zeros((0, d), np.float32)
    u0, v0, u1, v1, fu, fv = bilinear_cells(xy, 4, h4, w4)
    corner = np.stack([v0 * w4 + u0, v0 * w4 + u1, v1 * w4 + u0, v1 * w4 + u1])  # (4, n)
    pixels, rows = np.unique(corner, return_inverse=True)  # the K stride-4 pixels read; each corner's row
    py, px = np.divmod(pixels, w4)
    y0, y1, ly = upsample_taps(py, h8)
    x0, x1, lx = upsample_taps(px, w8)
    ly, lx = ly[:, None], lx[:, None]
    c8 = coarse.reshape(h8 * w8, d)
    up = ((1 - ly) * ((1 - lx) * c8[y0 * w8 + x0] + lx * c8[y0 * w8 + x1])
          + ly * ((1 - lx) * c8[y1 * w8 + x0] + lx * c8[y1 * w8 + x1]))  # (K, D)
    q = up + hidden.reshape(h4 * w4, e)[pixels] @ weight.T + bias
    q /= np.maximum(np.linalg.norm(q, axis=1, keepdims=True), np.float32(eps))
    rows = rows.reshape(corner.shape)
    return interpolate_corners(q[rows[0]], q[rows[1]], q[rows[2]], q[rows[3]], fu, fv)
