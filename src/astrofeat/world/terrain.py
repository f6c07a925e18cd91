"""Surface detail for small-body meshes: fractal relief, craters and boulders.

Each function returns a height field ``(V,)`` in metres, to be applied along the vertex normals
by the caller. Sizes follow power laws (cumulative ``N(>R) ~ R^-slope``): slope 2 for craters
(the equilibrium crater population) and about 3 for boulders (Bennu's and Itokawa's boulder
size-frequency distributions have cumulative slopes near -3).
"""
from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from astrofeat.world.noise import GradientNoise, fractal_noise


def power_law_radii(rng: np.random.Generator, n: int, r_min: float, r_max: float, slope: float) -> np.ndarray:
    """``n`` radii in ``[r_min, r_max]`` with cumulative distribution ``N(>R) ~ R^-slope``, largest first."""
    if n <= 0:
        return np.zeros(0)
    if not 0 < r_min <= r_max:
        raise ValueError(f"need 0 < r_min <= r_max, got {r_min}, {r_max}")
    u = rng.uniform(size=n)
    ratio = (r_min / r_max) ** slope
    r = r_min * (1.0 - u * (1.0 - ratio)) ** (-1.0 / slope)  # inverse of the truncated Pareto CDF
    return np.sort(r)[::-1]


def count_for_coverage(area: float, r_min: float, r_max: float, slope: float, coverage: float) -> int:
    """How many features of a power-law population cover ``coverage`` times ``area`` (sum of pi R^2)."""
    if coverage <= 0 or area <= 0:
        return 0
    # mean of R^2 under the truncated Pareto law of exponent `slope`
    a = slope
    if abs(a - 2.0) < 1e-9:
        mean_r2 = r_min**2 * 2.0 * np.log(r_max / r_min) / (1.0 - (r_min / r_max) ** 2)
    else:
        mean_r2 = (a / (a - 2.0)) * r_min**2 * (1.0 - (r_min / r_max) ** (a - 2.0)) / (1.0 - (r_min / r_max) ** a)
    return int(round(coverage * area / (np.pi * mean_r2)))


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _footprints(tree: cKDTree, vertices: np.ndarray, normals: np.ndarray, centre_idx: np.ndarray,
                reach: np.ndarray):
    """For each feature ``k``: the vertices ``idx`` within ``reach[k]`` on the same side of the
    surface, and their offsets ``(len(idx), 3)`` from the centre projected on its tangent plane."""
    centres = vertices[centre_idx]
    for k, (c, n, rad) in enumerate(zip(centres, normals[centre_idx], reach)):
        idx = np.asarray(tree.query_ball_point(c, rad), dtype=np.int64)
        if idx.size == 0:
            yield k, idx, np.zeros((0, 3))
            continue
        d = vertices[idx] - c
        along = d @ n
        # skip the far side of thin parts (necks, ridges): normals must agree, heights stay small
        keep = (normals[idx] @ n > 0.3) & (np.abs(along) < 0.8 * rad)
        yield k, idx[keep], d[keep] - along[keep, None] * n


def sample_sites(rng: np.random.Generator, weights: np.ndarray, n: int) -> np.ndarray:
    """``n`` vertex indices drawn with probability proportional to ``weights`` (vertex areas)."""
    p = np.asarray(weights, dtype=np.float64)
    return rng.choice(len(p), size=n, p=p / p.sum())


def crater_heights(vertices: np.ndarray, normals: np.ndarray, vertex_area: np.ndarray,
                   rng: np.random.Generator, n: int, r_min: float, r_max: float, slope: float = 2.0,
                   depth_ratio: tuple[float, float] = (0.1, 0.2), rim_ratio: float = 0.04,
                   base: np.ndarray | None = None, tree: cKDTree | None = None) -> np.ndarray:
    """Height field of ``n`` simple craters: parabolic bowl with a raised rim and an ejecta apron.

    A crater of radius ``R`` (rim crest) and depth/diameter ratio ``q`` has, at tangent-plane
    distance ``x = d / R``: ``h = -D + (D + H) x^2`` inside (``D = 2 q R`` below the pre-impact
    surface, ``H = 2 rim_ratio R`` rim height) and ``h = H (1 - t)^3``, ``t = (x - 1) / 1.2`` on the
    apron out to ``x = 2.2``. Craters are laid largest first; each one replaces, inside its bowl,
    the relief already there by that relief's local mean (younger craters overprint older ones).

    Args: ``vertices, normals (V, 3)``, ``vertex_area (V,)``; ``base (V,)`` optional existing
    heights to build on. Returns the new heights ``(V,)`` (``base`` plus craters).
    """
    h = np.zeros(len(vertices)) if base is None else np.array(base, dtype=np.float64)
    if n <= 0:
        return h
    tree = tree or cKDTree(vertices)
    radii = power_law_radii(rng, n, r_min, r_max, slope)
    sites = sample_sites(rng, vertex_area, n)
    q = rng.uniform(*depth_ratio, size=n)
    for k, idx, off in _footprints(tree, vertices, normals, sites, 2.2 * radii):
        if idx.size == 0:
            continue
        R = radii[k]
        x = np.linalg.norm(off, axis=1) / R
        D, H = 2.0 * q[k] * R, 2.0 * rim_ratio * R
        prof = np.where(x < 1.0, -D + (D + H) * x * x, H * (1.0 - np.clip((x - 1.0) / 1.2, 0, 1)) ** 3)
        inside = x < 1.0
        old = h[idx]
        mean_old = old[inside].mean() if inside.any() else old.mean()
        erase = 1.0 - _smoothstep((x - 0.85) / 0.3)  # 1 in the bowl, 0 beyond the rim
        h[idx] = old + erase * (mean_old - old) + prof
    return h


def boulder_heights(vertices: np.ndarray, normals: np.ndarray, vertex_area: np.ndarray,
                    rng: np.random.Generator, n: int, r_min: float, r_max: float, slope: float = 3.0,
                    aspect: tuple[float, float] = (0.5, 0.9), seed: int = 0,
                    base: np.ndarray | None = None, tree: cKDTree | None = None) -> np.ndarray:
    """Height field of ``n`` boulders: elongated, flat-topped, lumpy blocks.

    In the boulder's tangent plane, ``x`` is the elliptical distance (axes ``R`` and ``q R``,
    ``q`` in [0.55, 1], random orientation) divided by ``1 + 0.25 n1`` (an irregular outline);
    the height is ``h = A R (1 - x^p)^0.5 (1 + 0.3 n2)`` with ``A`` drawn from ``aspect``, ``p`` in
    [2, 4] (steeper sides for larger ``p``), ``n1`` gradient noise and ``n2`` ridged noise on the
    scale of ``R`` (facets). A boulder rests on the mean height of the ground under it, blending
    to the ground at its edge, and never lowers it. Returns ``(V,)`` heights (``base`` plus boulders).
    """
    h = np.zeros(len(vertices)) if base is None else np.array(base, dtype=np.float64)
    if n <= 0:
        return h
    tree = tree or cKDTree(vertices)
    radii = power_law_radii(rng, n, r_min, r_max, slope)
    sites = sample_sites(rng, vertex_area, n)
    amp = rng.uniform(*aspect, size=n)
    ratio = rng.uniform(0.55, 1.0, size=n)
    power = rng.uniform(2.0, 4.0, size=n)
    spin = rng.normal(size=(n, 3))
    offsets = rng.uniform(0.0, 256.0, size=(n, 3))
    field = GradientNoise(seed)  # one field, seen through a different offset by each boulder
    reach = 1.3 * radii  # room for the noisy outline
    for k, idx, off in _footprints(tree, vertices, normals, sites, reach):
        if idx.size == 0:
            continue
        R = radii[k]
        nrm = normals[sites[k]]
        t1 = np.cross(nrm, spin[k])
        t1 /= max(np.linalg.norm(t1), 1e-12)
        t2 = np.cross(nrm, t1)
        local = vertices[idx] / R + offsets[k]
        outline = 1.0 + 0.25 * field(0.8 * local)
        x = np.sqrt((off @ t1) ** 2 + ((off @ t2) / ratio[k]) ** 2) / (R * outline)
        inside = x < 1.0
        if not inside.any():
            continue
        idx, x, local = idx[inside], x[inside], local[inside]
        facets = 1.0 - 2.0 * np.abs(field(1.7 * local + 50.0))
        dome = amp[k] * R * np.sqrt(1.0 - x ** power[k]) * (1.0 + 0.3 * facets)
        ground = h[idx]
        level = ground + (ground.mean() - ground) * _smoothstep(2.0 * (1.0 - x))
        h[idx] = np.maximum(ground, level + dome)
    return h


def fractal_heights(vertices: np.ndarray, seed: int, amplitude: float, longest_wavelength: float,
                    shortest_wavelength: float, hurst: float = 0.8, ridged_fraction: float = 0.4) -> np.ndarray:
    """Self-affine fractal relief ``(V,)`` in metres: fBm plus ridged fBm over the given wavelengths.

    The largest octave has about ``amplitude`` metres of relief; each octave halves the wavelength
    and scales the amplitude by ``2^-hurst``. The ridged part gives rubble-like crests.
    """
    if amplitude <= 0 or longest_wavelength <= shortest_wavelength:
        return np.zeros(len(vertices))
    octaves = max(1, int(np.floor(np.log2(longest_wavelength / shortest_wavelength))) + 1)
    pers = 2.0 ** -hurst
    smooth = fractal_noise(vertices, seed, longest_wavelength, octaves, persistence=pers)
    ridge = fractal_noise(vertices, seed + 1, longest_wavelength / 2.0, max(1, octaves - 1),
                          persistence=pers, ridged=True)
    ridge -= ridge.mean()
    # fractal_noise is normalised by the octave weights; undo that so `amplitude` is the top octave's
    norm = (1 - pers**octaves) / (1 - pers)
    return amplitude * norm * ((1.0 - ridged_fraction) * smooth + ridged_fraction * ridge)


def vertex_areas(mesh: trimesh.Trimesh) -> np.ndarray:
    """Area attributed to each vertex: a third of each adjacent face's area, ``(V,)``."""
    a = np.zeros(len(mesh.vertices))
    np.add.at(a, mesh.faces.ravel(), np.repeat(mesh.area_faces / 3.0, 3))
    return a


def add_detail(mesh: trimesh.Trimesh, rng: np.random.Generator, seed: int, feature_max: float,
               edge: float, relief: float, crater_coverage: float, boulder_coverage: float,
               fractal_amplitude: float) -> trimesh.Trimesh:
    """Displace ``mesh`` along its vertex normals by fractal relief, craters and boulders.

    Args:
        mesh: the surface in metres. rng, seed: sources of the feature fields.
        feature_max: largest crater radius and fractal wavelength, metres (boulders: 0.4 of it).
        edge: the mesh's edge length, metres: the smallest features span a few edges.
        relief: scale of all heights (0: return ``mesh`` unchanged).
        crater_coverage, boulder_coverage: summed feature area over the surface area.
        fractal_amplitude: relief of the top fractal octave, metres.

    Returns:
        A new mesh with the same faces.
    """
    if relief <= 0:
        return mesh
    V = np.asarray(mesh.vertices)
    N = np.asarray(mesh.vertex_normals)
    area = vertex_areas(mesh)
    total = float(area.sum())
    tree = cKDTree(V)
    h = fractal_heights(V, seed + 101, fractal_amplitude * relief, feature_max, 2.0 * edge)
    c_lo, c_hi = 2.5 * edge, max(feature_max, 3.0 * edge)
    n_c = min(count_for_coverage(total, c_lo, c_hi, 2.0, crater_coverage), 20000)
    # depth/diameter from degraded (0.05) to fresh (0.18) simple craters
    h = crater_heights(V, N, area, rng, n_c, c_lo, c_hi, depth_ratio=(0.05 * relief, 0.18 * relief),
                       rim_ratio=0.035 * relief, base=h, tree=tree)
    b_lo, b_hi = 1.6 * edge, max(0.4 * feature_max, 2.0 * edge)
    n_b = min(count_for_coverage(total, b_lo, b_hi, 3.0, boulder_coverage), 20000)
    h = boulder_heights(V, N, area, rng, n_b, b_lo, b_hi, aspect=(0.45 * relief, 0.85 * relief),
                        seed=seed + 202, base=h, tree=tree)
    return trimesh.Trimesh(vertices=V + N * h[:, None], faces=np.asarray(mesh.faces), process=False,
                           validate=False)
