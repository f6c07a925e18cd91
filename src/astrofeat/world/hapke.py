"""Hapke 2012 bidirectional reflectance of a particulate surface (sec. IV-C, Table 3).

The model (Hapke, *Theory of Reflectance and Emittance Spectroscopy*, 2nd ed. 2012, eq. 12.55;
Hapke 1984 for roughness, Hapke 2002 for the H function, Hapke 2008 for porosity):

    r(i, e, g) = K w / (4 pi) * mu0e / (mu0e + mue)
                 * [p(g) (1 + B_S0 B_S(g)) + H(mu0e / K) H(mue / K) - 1]
                 * [1 + B_C0 B_C(g)] * S(i, e, psi)

- ``r`` is the **bidirectional reflectance** in 1/sr: scattered radiance divided by the incident
  irradiance on a plane perpendicular to the Sun direction. ``I/F = pi r``, ``REFF = pi r / mu0``,
  and a Lambertian surface of albedo ``A`` has ``r = A mu0 / pi``. A renderer multiplies ``r`` by
  the solar irradiance to get radiance.
- ``K = -ln(1 - 1.209 phi^(2/3)) / (1.209 phi^(2/3))`` is the porosity factor of filling factor
  ``phi`` (``K = 1`` at ``phi = 0``, the default: Table 3 fits no porosity).
- ``B_S(g) = 1 / (1 + tan(g/2) / h_S)``: shadow-hiding opposition effect (SHOE).
- ``B_C(g) = (1 + (1 - exp(-z)) / z) / (2 (1 + z)^2)``, ``z = tan(g/2) / h_C``: coherent-
  backscatter opposition effect (CBOE), off by default (``B_C0 = 0``) as in Table 3.
- ``p(g)``: two-lobe Henyey–Greenstein function in the phase angle ``g``,
  ``p = (1+c)/2 (1-b^2)/(1 - 2b cos g + b^2)^1.5 + (1-c)/2 (1-b^2)/(1 + 2b cos g + b^2)^1.5``.
- ``H``: Ambartsumian–Chandrasekhar function of isotropic scatterers, Hapke's 2002 approximation
  (relative error below 1 %), :func:`h_function`.
- ``S``, ``mu0e``, ``mue``: Hapke 1984 macroscopic roughness of mean slope ``theta_bar``.

**Mapping of Table 3's g = -0.32.** Table 3 (a fit to Bennu light curves) gives one asymmetry
parameter. A single-lobe HG function of asymmetry ``xi`` (``xi < 0``: backscattering) is exactly
the two-lobe function with ``b = |xi|`` and ``c = +1`` (``c = -1`` for ``xi > 0``): its mean
scattering cosine ``-b c`` equals ``xi``. So ``g = -0.32`` maps to ``b = 0.32, c = 1`` with no
invented second parameter; set ``phase_b``/``phase_c`` to use a genuine two-lobe function.

All angle arguments are arrays that broadcast together; the computation is vectorised.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

_PERTURBED = ("w", "b_s0", "h_s", "g", "theta_bar_deg", "b_c0", "h_c", "phase_b", "phase_c")
# physical ranges that perturbed parameters are clipped to
_CLIP = {
    "w": (1e-4, 0.999), "b_s0": (0.0, 10.0), "h_s": (1e-3, 1.0), "g": (-0.9, 0.9),
    "theta_bar_deg": (0.0, 60.0), "b_c0": (0.0, 10.0), "h_c": (1e-3, 1.0),
    "phase_b": (0.0, 0.95), "phase_c": (-1.0, 1.0),
}


@dataclass(frozen=True)
class HapkeParams:
    """Hapke 2012 parameters; defaults are Table 3 (Bennu light-curve fit).

    w:              single-scattering albedo ``w0`` (Table 3: 0.31).
    b_s0:           SHOE amplitude ``B_S0`` (Table 3 ``B0``: 3.9).
    h_s:            SHOE angular width ``h_S`` (Table 3 ``h``: 0.11).
    g:              single-lobe HG asymmetry ``xi`` (Table 3: -0.32, backscattering); used when
                    ``phase_b``/``phase_c`` are unset, as ``b = |g|``, ``c = -sign(g)``.
    theta_bar_deg:  mean slope angle of macroscopic roughness, degrees (Table 3: 20).
    b_c0, h_c:      CBOE amplitude and width (``b_c0 = 0``: off).
    filling_factor: ``phi`` for the porosity factor ``K`` (0: ``K = 1``).
    phase_b, phase_c: explicit two-lobe HG ``b`` in [0, 1) and ``c`` in [-1, 1]; both or neither.
    multiple_scattering: ``False`` drops the ``H H - 1`` term (single scattering only).
    """

    w: float = 0.31
    b_s0: float = 3.9
    h_s: float = 0.11
    g: float = -0.32
    theta_bar_deg: float = 20.0
    b_c0: float = 0.0
    h_c: float = 0.05
    filling_factor: float = 0.0
    phase_b: float | None = None
    phase_c: float | None = None
    multiple_scattering: bool = True

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, rule: str) -> None:
            if not ok:
                raise ValueError(f"HapkeParams.{name} = {getattr(self, name)!r}: must be {rule}")

        need(0.0 <= self.w < 1.0, "w", "in [0, 1)")
        need(self.b_s0 >= 0.0, "b_s0", ">= 0")
        need(self.h_s > 0.0, "h_s", "> 0")
        need(-1.0 < self.g < 1.0, "g", "in (-1, 1)")
        need(0.0 <= self.theta_bar_deg < 90.0, "theta_bar_deg", "in [0, 90)")
        need(self.b_c0 >= 0.0, "b_c0", ">= 0")
        need(self.h_c > 0.0, "h_c", "> 0")
        need(0.0 <= self.filling_factor <= 0.752, "filling_factor", "in [0, 0.752] (Hapke 2008)")
        need((self.phase_b is None) == (self.phase_c is None), "phase_b", "set together with phase_c")
        if self.phase_b is not None:
            need(0.0 <= self.phase_b < 1.0, "phase_b", "in [0, 1)")
            need(-1.0 <= self.phase_c <= 1.0, "phase_c", "in [-1, 1]")
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float):
                need(math.isfinite(v), f.name, "finite")

    @property
    def porosity_factor(self) -> float:
        """``K`` of Hapke 2008 (eq. 7.45b of the 2012 book); 1 for ``filling_factor = 0``."""
        if self.filling_factor == 0.0:
            return 1.0
        x = 1.209 * self.filling_factor ** (2.0 / 3.0)
        return -math.log(1.0 - x) / x

    @property
    def two_lobe(self) -> tuple[float, float]:
        """``(b, c)`` of the two-lobe HG function (see the module docstring for the mapping of g)."""
        if self.phase_b is not None:
            return float(self.phase_b), float(self.phase_c)
        return abs(self.g), (1.0 if self.g <= 0 else -1.0)

    def perturbed(self, rng: np.random.Generator, sigma2: float = 0.2) -> "HapkeParams":
        """A copy with each parameter multiplied by ``exp(N(0, sigma2))`` (sec. IV-C), clipped.

        Perturbed: ``w, b_s0, h_s, g, theta_bar_deg, b_c0, h_c`` and ``phase_b, phase_c`` when set
        (a factor keeps ``g``'s sign). ``filling_factor`` is a property of the regolith model, not
        of Table 3, and stays. Nine normal draws are always taken, so the stream stays aligned.
        """
        if sigma2 < 0:
            raise ValueError(f"sigma2 must be >= 0, got {sigma2}")
        factors = np.exp(rng.normal(0.0, math.sqrt(sigma2), size=len(_PERTURBED)))
        new = {}
        for name, k in zip(_PERTURBED, factors):
            v = getattr(self, name)
            if v is None:
                continue
            lo, hi = _CLIP[name]
            new[name] = float(np.clip(v * k, lo, hi))
        return replace(self, **new)


def h_function(x: np.ndarray, w: np.ndarray | float) -> np.ndarray:
    """Ambartsumian–Chandrasekhar H function of isotropic scatterers, Hapke (2002) eq. 13.

    ``H(x) = 1 / (1 - w x [r0 + (1 - 2 r0 x) / 2 ln((1 + x) / x)])``, ``r0 = (1 - g) / (1 + g)``,
    ``g = sqrt(1 - w)``. ``x > 0`` and ``w`` in [0, 1] broadcast together.
    """
    x = np.asarray(x)
    gam = np.sqrt(1.0 - w)
    r0 = (1.0 - gam) / (1.0 + gam)
    return 1.0 / (1.0 - w * x * (r0 + 0.5 * (1.0 - 2.0 * r0 * x) * np.log1p(1.0 / x)))


def phase_function(params: HapkeParams, phase_rad: np.ndarray | None = None,
                   cos_phase: np.ndarray | None = None) -> np.ndarray:
    """Two-lobe Henyey–Greenstein ``p(g)`` (normalised: its mean over the sphere is 1).

    Give the phase angle ``phase_rad`` or its cosine ``cos_phase``.
    """
    b, c = params.two_lobe
    cg = np.cos(phase_rad) if cos_phase is None else cos_phase
    one_b2 = 1.0 - b * b
    d_back = 1.0 - 2.0 * b * cg + b * b
    p = (0.5 * (1.0 + c) * one_b2) / (d_back * np.sqrt(d_back))  # x * sqrt(x): faster than x**1.5
    if c < 1.0:
        d_fwd = 1.0 + 2.0 * b * cg + b * b
        p = p + (0.5 * (1.0 - c) * one_b2) / (d_fwd * np.sqrt(d_fwd))
    return p


def _cos_azimuth(mu0: np.ndarray, mu: np.ndarray, cos_phase: np.ndarray) -> np.ndarray:
    """``cos psi`` from ``cos g = mu0 mu + sin i sin e cos psi`` (1 where ``i`` or ``e`` is 0)."""
    s = np.sqrt(np.maximum((1.0 - mu0 * mu0) * (1.0 - mu * mu), 0.0))
    num = cos_phase - mu0 * mu
    ok = s > 1e-9
    return np.where(ok, np.clip(num / np.where(ok, s, 1.0), -1.0, 1.0), 1.0)


def azimuth_from_phase(mu0: np.ndarray, mu: np.ndarray, phase_rad: np.ndarray) -> np.ndarray:
    """Azimuth ``psi`` between the incidence and emission planes from ``cos g = mu0 mu + sin i sin e cos psi``.

    ``psi`` is in [0, pi]; where ``i`` or ``e`` is 0 the azimuth is undefined and 0 is returned.
    """
    return np.arccos(_cos_azimuth(np.asarray(mu0), np.asarray(mu), np.cos(phase_rad)))


def roughness(mu0: np.ndarray, mu: np.ndarray, psi_rad: np.ndarray, theta_bar_rad: float,
              cos_psi: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hapke (1984) macroscopic roughness: effective cosines and shadowing, ``(mu0e, mue, S)``.

    Hapke 1984 eqs. 46-51 (book 2012 sec. 12.4), for ``i <= e`` and the mirrored case ``e < i``,
    written with ``a`` the larger and ``b`` the smaller of ``i, e``:
    ``chi = 1 / sqrt(1 + pi tan^2 theta)``, ``E1(x) = exp(-2 cot theta cot x / pi)``,
    ``E2(x) = exp(-cot^2 theta cot^2 x / pi)``,
    ``eta(x) = chi [cos x + sin x tan theta E2(x) / (2 - E1(x))]``,
    ``D = 2 - E1(a) - (psi / pi) E1(b)``,
    ``mu_b' = chi [cos b + sin b tan theta (cos psi E2(a) + sin^2(psi/2) E2(b)) / D]``,
    ``mu_a' = chi [cos a + sin a tan theta (E2(a) - sin^2(psi/2) E2(b)) / D]``,
    ``f = exp(-2 tan(psi/2))``, ``S = mue mu0 chi / (eta(e) eta(i) [1 - f + f chi cos b / eta(b)])``.

    Args: arrays ``mu0, mu`` in (0, 1] and ``psi_rad`` in [0, pi] (optionally its cosine, to
    skip a ``cos``); ``theta_bar_rad > 0``. Returns three arrays of the broadcast shape.
    """
    t = math.tan(theta_bar_rad)
    chi = 1.0 / math.sqrt(1.0 + math.pi * t * t)
    cot_t = 1.0 / t
    if cos_psi is None:
        cos_psi = np.cos(psi_rad)
    # work with the larger angle "a" and the smaller "b" rather than i and e: one formula, no branches
    cos_a = np.minimum(mu0, mu)
    cos_b = np.maximum(mu0, mu)
    sin_a = np.sqrt(np.maximum(1.0 - cos_a * cos_a, 1e-12))
    sin_b = np.sqrt(np.maximum(1.0 - cos_b * cos_b, 1e-12))
    cot_a = cos_a / sin_a
    cot_b = cos_b / sin_b
    e1_a = np.exp(-(2.0 / math.pi) * cot_t * cot_a)
    e1_b = np.exp(-(2.0 / math.pi) * cot_t * cot_b)
    e2_a = np.exp(-(cot_t * cot_t / math.pi) * cot_a * cot_a)
    e2_b = np.exp(-(cot_t * cot_t / math.pi) * cot_b * cot_b)
    eta_a = chi * (cos_a + sin_a * t * e2_a / (2.0 - e1_a))
    eta_b = chi * (cos_b + sin_b * t * e2_b / (2.0 - e1_b))

    s2 = 0.5 * (1.0 - cos_psi)  # sin^2(psi / 2)
    denom = 2.0 - e1_a - (psi_rad / math.pi) * e1_b
    mu_b_eff = chi * (cos_b + sin_b * t * (cos_psi * e2_a + s2 * e2_b) / denom)
    mu_a_eff = chi * (cos_a + sin_a * t * (e2_a - s2 * e2_b) / denom)
    i_le_e = (mu0 >= mu).astype(mu_a_eff.dtype)  # 1 where i is the smaller angle
    mu0e = mu_a_eff + i_le_e * (mu_b_eff - mu_a_eff)
    mue = mu_b_eff + mu_a_eff - mu0e

    # tan(psi/2) = sqrt((1 - cos psi) / (1 + cos psi)); f -> 0 as psi -> pi
    tan_half = np.sqrt(s2 / np.maximum(1.0 - s2, 1e-30))
    f = np.exp(-2.0 * np.minimum(tan_half, 1e4))
    S = mue * mu0 * chi / (eta_a * eta_b * (1.0 - f + f * chi * cos_b / eta_b))
    return mu0e, mue, S


def reflectance(params: HapkeParams, mu0: np.ndarray, mu: np.ndarray, phase_rad: np.ndarray,
                psi_rad: np.ndarray | None = None, w_offset: np.ndarray | None = None,
                dtype: type = np.float32) -> np.ndarray:
    """Hapke 2012 bidirectional reflectance ``r`` (1/sr; radiance / incident irradiance).

    Args:
        params: model parameters (:class:`HapkeParams`; Table 3 by default).
        mu0: cosine of the incidence angle ``i`` (local surface normal vs Sun direction).
        mu: cosine of the emission angle ``e`` (normal vs direction to the camera).
        phase_rad: phase angle ``g`` (Sun-surface-camera), radians.
        psi_rad: azimuth between the incidence and emission planes, radians in [0, pi];
            derived from ``mu0, mu, g`` when ``None`` (:func:`azimuth_from_phase`).
        w_offset: *relative* albedo offset (e.g. :func:`astrofeat.world.albedo.albedo_noise`
            interpolated to the pixels): the local single-scattering albedo is
            ``w (1 + w_offset)``, clipped to [0, 0.999999].
        dtype: computation and result dtype. float32 (default) is ~4x faster than float64
            (numpy's float64 ``cos``/``exp`` are scalar code) and far more precise than 8 bits.

    All arrays broadcast to one shape ``(...)``; the result has that shape and is 0 where
    ``mu0 <= 0`` or ``mu <= 0`` (or either is not finite).
    """
    dtype = np.dtype(dtype)
    if dtype.kind != "f":
        raise ValueError(f"dtype must be a float type, got {dtype}")
    arrays = [np.asarray(mu0), np.asarray(mu), np.asarray(phase_rad)]
    if psi_rad is not None:
        arrays.append(np.asarray(psi_rad))
    if w_offset is not None:
        arrays.append(np.asarray(w_offset))
    arrays = [a.astype(dtype, copy=False) for a in np.broadcast_arrays(*arrays)]
    shape = arrays[0].shape
    with np.errstate(invalid="ignore"):
        valid = (arrays[0] > 0) & (arrays[1] > 0) & (arrays[0] < 2) & (arrays[1] < 2)
    out = np.zeros(shape, dtype)
    if not valid.any():
        return out
    all_valid = bool(valid.all())
    sub = [np.ascontiguousarray(a) for a in arrays] if all_valid else [a[valid] for a in arrays]
    m0, m, g = np.minimum(sub[0], 1.0), np.minimum(sub[1], 1.0), sub[2]
    k = 3
    cos_g = np.cos(g)
    if psi_rad is not None:
        psi = np.clip(sub[k], 0.0, math.pi)
        cos_psi = np.cos(psi)
        k += 1
    else:
        cos_psi = None
    w = dtype.type(params.w)
    if w_offset is not None:
        w = np.clip(params.w * (1.0 + sub[k]), 0.0, 0.999999)

    K = params.porosity_factor
    # tan(g/2) from cos g; g is clamped below pi so that the opposition terms stay finite
    tan_half = np.sqrt((1.0 - cos_g) / np.maximum(1.0 + cos_g, 1e-6))
    shoe = 1.0 + params.b_s0 / (1.0 + tan_half / params.h_s)
    single = phase_function(params, cos_phase=cos_g) * shoe

    theta = math.radians(params.theta_bar_deg)
    if theta > 0.0:
        if cos_psi is None:
            cos_psi = _cos_azimuth(m0, m, cos_g)
            psi = np.arccos(cos_psi)
        mu0e, mue, S = roughness(m0, m, psi, theta, cos_psi=cos_psi)
    else:
        mu0e, mue, S = m0, m, 1.0

    if params.multiple_scattering:
        bracket = single + h_function(mu0e / K, w) * h_function(mue / K, w) - 1.0
    else:
        bracket = single
    r = (K / (4.0 * math.pi)) * w * mu0e / (mu0e + mue) * bracket * S
    if params.b_c0 > 0.0:
        z = tan_half / params.h_c
        zs = np.maximum(z, 1e-6)
        bc = np.where(z > 1e-6, (1.0 + (-np.expm1(-zs)) / zs) / (2.0 * (1.0 + zs) ** 2), 1.0)
        r = r * (1.0 + params.b_c0 * bc)
    r = np.asarray(r, dtype=dtype)
    if all_valid:
        return r.reshape(shape)
    out[valid] = r
    return out
