"""Procedural albedo texture of a body (sec. IV-C).

The paper draws a zero-mean texture per image pair from a Gaussian process (white noise plus two
Matérn kernels on the vertex coordinates, and a high-frequency component modulated by the
low-frequency amplitude) and adds it to the body's single-scattering albedo ``w``. It notes that
3-D Perlin noise would be simpler; this module does that: two fractal gradient-noise fields on the
body-fixed vertex coordinates, the fine one modulated by the magnitude of the coarse one.

The result is a *relative* offset ``a``: the local single-scattering albedo is ``w * (1 + a)``
(see :func:`astrofeat.world.hapke.reflectance`, argument ``w_offset``).
"""
from __future__ import annotations

import numpy as np

from astrofeat.world.noise import fractal_noise


def albedo_noise(vertices: np.ndarray, seed: int, amplitude: float = 0.15,
                 base_wavelength_m: float | None = None, octaves: int = 5,
                 fine_fraction: float = 0.35) -> np.ndarray:
    """Zero-mean relative albedo offset per vertex.

    Args:
        vertices: ``(V, 3)`` body-fixed positions in metres.
        seed: texture seed (a new one per image pair reproduces the paper's augmentation).
        amplitude: the offsets span ``[-amplitude, amplitude]`` (0.15 = +-15 %).
        base_wavelength_m: wavelength of the coarsest octave; default a third of the bounding radius.
        octaves: octaves of the coarse field; each halves the wavelength.
        fine_fraction: weight of the fine field (wavelength 1/32 of the base), whose local
            amplitude follows the coarse field's magnitude, as in the paper's modulated component.

    Returns:
        ``(V,)`` float64 with mean 0 and ``max |a| == amplitude`` (all zeros if ``amplitude == 0``).
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"vertices must have shape (V, 3) with V > 0, got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices contain non-finite coordinates")
    if not 0.0 <= amplitude < 1.0:
        raise ValueError(f"amplitude is a relative albedo offset in [0, 1), got {amplitude}")
    if amplitude == 0.0:
        return np.zeros(len(v))
    if base_wavelength_m is None:
        base_wavelength_m = max(float(np.linalg.norm(v, axis=1).max()) / 3.0, 1e-6)
    coarse = fractal_noise(v, seed, base_wavelength_m, octaves, persistence=0.55)
    fine = fractal_noise(v, seed + 7919, base_wavelength_m / 32.0, 2, persistence=0.5)
    # fine grain is stronger where the coarse texture departs most from its mean
    mag = np.abs(coarse - coarse.mean())
    a = coarse + fine_fraction * fine * (0.3 + mag / max(mag.max(), 1e-12))
    a -= a.mean()
    peak = np.abs(a).max()
    if peak == 0.0:
        return np.zeros(len(v))
    a *= amplitude / peak
    return a
