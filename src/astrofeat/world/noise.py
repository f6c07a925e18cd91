"""Seeded 3-D gradient noise and its fractal sums, vectorised over point sets.

The synthetic world uses one noise primitive for everything procedural: the low-order deformation
of a body outline, the fine relief added to coarse shape models, and the albedo texture
(sec. IV-C suggests Perlin noise instead of the paper's Gaussian-process texture).

Gradient noise here is classic lattice gradient noise: pseudo-random unit gradients on the integer
lattice, a quintic fade curve, and trilinear blending of the eight corner contributions. Each
octave of a fractal sum sees the points through its own random rotation and offset, so lattice
axes never line up between octaves.
"""
from __future__ import annotations

import numpy as np

_TABLE = 256  # lattice hash period


class GradientNoise:
    """One seeded gradient-noise field ``n: R^3 -> [-1, 1]`` (zero mean over space).

    Args:
        seed: any integer; the same seed gives the same field on every machine.
    """

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x6E6F6973]))
        perm = rng.permutation(_TABLE)
        self._perm = np.concatenate([perm, perm]).astype(np.int64)  # look-ups reach index 511
        g = rng.normal(size=(_TABLE, 3))
        g /= np.linalg.norm(g, axis=1, keepdims=True)
        self._gx, self._gy, self._gz = (np.ascontiguousarray(g[:, k]) for k in range(3))

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Noise at ``points (N, 3)`` in lattice units; returns ``(N,)`` float64 in about [-1, 1]."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {p.shape}")
        cell = np.floor(p)
        f = p - cell
        i = cell.astype(np.int64) & 255
        u = f * f * f * (f * (f * 6.0 - 15.0) + 10.0)  # quintic fade: C2-continuous across cells
        perm, gx, gy, gz = self._perm, self._gx, self._gy, self._gz
        fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
        # hash the 8 corners level by level (x, then y, then z): 14 table look-ups, not 24
        hx = (perm[i[:, 0]], perm[i[:, 0] + 1])
        out = np.zeros(len(p))
        for dx in (0, 1):
            wx = u[:, 0] if dx else 1.0 - u[:, 0]
            for dy in (0, 1):
                wy = u[:, 1] if dy else 1.0 - u[:, 1]
                hxy = perm[hx[dx] + i[:, 1] + dy]
                for dz in (0, 1):
                    wz = u[:, 2] if dz else 1.0 - u[:, 2]
                    h = perm[hxy + i[:, 2] + dz]
                    dot = gx[h] * (fx - dx) + gy[h] * (fy - dy) + gz[h] * (fz - dz)
                    out += (wx * wy * wz) * dot
        # the raw range of 3-D gradient noise is about +-sqrt(3)/2; rescale to about +-1
        return out * (2.0 / np.sqrt(3.0))


def _octave_frames(seed: int, octaves: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-octave random rotations ``(O, 3, 3)`` and lattice offsets ``(O, 3)``."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x6F637476]))
    q = rng.normal(size=(octaves, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], 1)
    return R, rng.uniform(0.0, _TABLE, size=(octaves, 3))


def fractal_noise(points: np.ndarray, seed: int, base_wavelength: float, octaves: int = 5,
                  persistence: float = 0.5, lacunarity: float = 2.0, ridged: bool = False) -> np.ndarray:
    """Fractal (fBm) sum of gradient noise at ``points (N, 3)``; returns ``(N,)`` float64.

    Octave ``k`` has wavelength ``base_wavelength / lacunarity**k`` and amplitude
    ``persistence**k``; the sum is divided by the total amplitude, so it stays in about [-1, 1].
    ``ridged=True`` sums ``1 - 2 |n|`` instead of ``n``: sharp crests, like rock and rubble edges.
    ``persistence = lacunarity**-H`` gives a self-affine surface of Hurst exponent ``H``.
    """
    if base_wavelength <= 0 or not np.isfinite(base_wavelength):
        raise ValueError(f"base_wavelength must be positive and finite, got {base_wavelength}")
    if octaves < 1:
        raise ValueError(f"octaves must be >= 1, got {octaves}")
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    field = GradientNoise(seed)
    R, offset = _octave_frames(seed, octaves)
    total = np.zeros(len(p))
    norm = 0.0
    for k in range(octaves):
        freq = lacunarity**k / base_wavelength
        amp = persistence**k
        n = field((p * freq) @ R[k].T + offset[k])
        total += amp * ((1.0 - 2.0 * np.abs(n)) if ridged else n)
        norm += amp
    return total / norm
