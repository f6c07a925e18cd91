"""Hapke 2012 BRDF against values computed here, independently, from the published formulas."""
from __future__ import annotations

import math

import numpy as np
import pytest

from astrofeat.world.hapke import (
    HapkeParams,
    azimuth_from_phase,
    h_function,
    phase_function,
    reflectance,
    roughness,
)

F64 = np.float64


def _phase_angle(mu0, mu, psi):
    s = np.sqrt((1 - np.square(mu0)) * (1 - np.square(mu)))
    return np.arccos(np.clip(np.multiply(mu0, mu) + s * np.cos(psi), -1, 1))


def _random_geometry(n, seed=0):
    rng = np.random.default_rng(seed)
    mu0 = rng.uniform(0.05, 1.0, n)
    mu = rng.uniform(0.05, 1.0, n)
    psi = rng.uniform(0.0, math.pi, n)
    return mu0, mu, psi, _phase_angle(mu0, mu, psi)


# ---- an independent scalar transcription of the formulas, explicit cases, math module only ----

def ref_h(x, w):  # Hapke 2002 eq. 13
    gam = math.sqrt(1 - w)
    r0 = (1 - gam) / (1 + gam)
    return 1 / (1 - w * x * (r0 + (1 - 2 * r0 * x) / 2 * math.log((1 + x) / x)))


def ref_hg(g, xi):  # single-lobe Henyey-Greenstein in the phase angle, xi < 0 backscattering
    return (1 - xi**2) / (1 + 2 * xi * math.cos(g) + xi**2) ** 1.5


def ref_roughness(i, e, psi, tb):  # Hapke 1984 eqs. 46-51, both cases written out
    t = math.tan(tb)
    chi = 1 / math.sqrt(1 + math.pi * t * t)

    def E1(x):
        return math.exp(-2 / math.pi / t / math.tan(x)) if x > 0 else 0.0

    def E2(x):
        return math.exp(-1 / math.pi / t**2 / math.tan(x) ** 2) if x > 0 else 0.0

    def eta(x):
        return chi * (math.cos(x) + math.sin(x) * t * E2(x) / (2 - E1(x)))

    f = math.exp(-2 * math.tan(psi / 2)) if psi < math.pi - 1e-9 else 0.0
    s2 = math.sin(psi / 2) ** 2
    if i <= e:
        d = 2 - E1(e) - psi / math.pi * E1(i)
        mu0e = chi * (math.cos(i) + math.sin(i) * t * (math.cos(psi) * E2(e) + s2 * E2(i)) / d)
        mue = chi * (math.cos(e) + math.sin(e) * t * (E2(e) - s2 * E2(i)) / d)
        S = mue / eta(e) * math.cos(i) / eta(i) * chi / (1 - f + f * chi * math.cos(i) / eta(i))
    else:
        d = 2 - E1(i) - psi / math.pi * E1(e)
        mu0e = chi * (math.cos(i) + math.sin(i) * t * (E2(i) - s2 * E2(e)) / d)
        mue = chi * (math.cos(e) + math.sin(e) * t * (math.cos(psi) * E2(i) + s2 * E2(e)) / d)
        S = mue / eta(e) * math.cos(i) / eta(i) * chi / (1 - f + f * chi * math.cos(e) / eta(e))
    return mu0e, mue, S


def ref_reflectance(mu0, mu, psi, w=0.31, b0=3.9, h=0.11, xi=-0.32, theta_deg=20.0, ms=True):
    i, e = math.acos(mu0), math.acos(mu)
    g = math.acos(max(-1.0, min(1.0, mu0 * mu + math.sin(i) * math.sin(e) * math.cos(psi))))
    if theta_deg > 0:
        m0e, me, S = ref_roughness(i, e, psi, math.radians(theta_deg))
    else:
        m0e, me, S = mu0, mu, 1.0
    shoe = 1 + b0 / (1 + math.tan(g / 2) / h)
    m = ref_h(m0e, w) * ref_h(me, w) - 1 if ms else 0.0
    return w / (4 * math.pi) * m0e / (m0e + me) * (ref_hg(g, xi) * shoe + m) * S


def numerical_h(w, x, n=200, iters=300):
    """Chandrasekhar's H for isotropic scattering: 1/H(x) = sqrt(1-w) + w/2 int_0^1 u H(u)/(x+u) du.

    Solved by damped fixed-point iteration on Gauss-Legendre nodes (plain iteration oscillates at w = 1).
    """
    u, wt = np.polynomial.legendre.leggauss(n)
    u, wt = 0.5 * (u + 1), 0.5 * wt
    H = np.ones(n)
    for _ in range(iters):
        H = 0.5 * H + 0.5 / (math.sqrt(1 - w) + w / 2 * ((wt * u * H)[None, :] / (u[:, None] + u[None, :])).sum(1))
    x = np.atleast_1d(x)
    return 1 / (math.sqrt(1 - w) + w / 2 * ((wt * u * H)[None, :] / (x[:, None] + u[None, :])).sum(1))


# ---- H function ----

def test_numerical_h_matches_chandrasekhar_table():
    # Chandrasekhar (1960), conservative isotropic scattering: H(0.5) = 2.0128, H(1) = 2.9078
    np.testing.assert_allclose(numerical_h(1.0, [0.5, 1.0]), [2.0128, 2.9078], atol=2e-4)


@pytest.mark.parametrize("w", [0.1, 0.31, 0.6, 0.9, 0.99, 1.0])
def test_h_function_within_one_percent_of_integral_equation(w):
    x = np.linspace(0.02, 1.0, 25)
    exact = numerical_h(w, x)
    approx = h_function(x, w)
    assert np.max(np.abs(approx / exact - 1)) < 0.01  # Hapke (2002): error below 1 %


# ---- limiting cases against the independent transcription ----

def test_smooth_single_scattering_no_opposition_is_lommel_seeliger_times_hg():
    p = HapkeParams(b_s0=0.0, theta_bar_deg=0.0, multiple_scattering=False)
    mu0, mu, psi, g = _random_geometry(200)
    want = p.w / (4 * np.pi) * mu0 / (mu0 + mu) * np.array([ref_hg(x, -0.32) for x in g])
    got = reflectance(p, mu0, mu, g, dtype=F64)
    np.testing.assert_allclose(got, want, rtol=1e-10)


def test_smooth_surface_with_opposition_and_multiple_scattering():
    p = HapkeParams(theta_bar_deg=0.0)
    mu0, mu, psi, g = _random_geometry(200, seed=1)
    want = [ref_reflectance(a, b, c, theta_deg=0.0) for a, b, c in zip(mu0, mu, psi)]
    np.testing.assert_allclose(reflectance(p, mu0, mu, g, dtype=F64), want, rtol=1e-10)


def test_zero_roughness_limit_is_continuous():
    mu0, mu, psi, g = _random_geometry(200, seed=2)
    smooth = reflectance(HapkeParams(theta_bar_deg=0.0), mu0, mu, g, psi, dtype=F64)
    nearly = reflectance(HapkeParams(theta_bar_deg=1e-3), mu0, mu, g, psi, dtype=F64)
    np.testing.assert_allclose(nearly, smooth, rtol=1e-4)


def test_no_opposition_effect_when_b0_zero():
    p = HapkeParams(b_s0=0.0)
    mu0, mu, psi, g = _random_geometry(100, seed=3)
    want = [ref_reflectance(a, b, c, b0=0.0) for a, b, c in zip(mu0, mu, psi)]
    np.testing.assert_allclose(reflectance(p, mu0, mu, g, psi, dtype=F64), want, rtol=1e-9)
    # and the surge itself: at g = 0 the single-scattering term is (1 + B0) times larger
    on = reflectance(HapkeParams(theta_bar_deg=0, multiple_scattering=False), 0.8, 0.8, 0.0, dtype=F64)
    off = reflectance(HapkeParams(theta_bar_deg=0, multiple_scattering=False, b_s0=0.0), 0.8, 0.8, 0.0,
                      dtype=F64)
    assert on / off == pytest.approx(1 + 3.9)


def test_rough_surface_matches_transcription_in_both_cases():
    p = HapkeParams()
    mu0, mu, psi, g = _random_geometry(300, seed=4)
    assert (mu0 > mu).any() and (mu0 < mu).any()  # both branches, i < e and e < i
    want = np.array([ref_reflectance(a, b, c) for a, b, c in zip(mu0, mu, psi)])
    np.testing.assert_allclose(reflectance(p, mu0, mu, g, psi, dtype=F64), want, rtol=1e-9)
    # single scattering only (the H = 1 path) on a rough surface
    p1 = HapkeParams(multiple_scattering=False)
    want1 = np.array([ref_reflectance(a, b, c, ms=False) for a, b, c in zip(mu0, mu, psi)])
    np.testing.assert_allclose(reflectance(p1, mu0, mu, g, psi, dtype=F64), want1, rtol=1e-9)


def test_roughness_is_neutral_at_normal_incidence_and_emission():
    mu0e, mue, S = roughness(np.array([1.0]), np.array([1.0]), np.array([0.0]), math.radians(30))
    assert S[0] == pytest.approx(1.0, abs=1e-9)
    assert mu0e[0] == pytest.approx(mue[0])


def test_roughness_darkens_grazing_incidence():
    # Sun near the horizon, camera overhead: tilted facets shadow each other
    g = math.acos(0.1)
    smooth = reflectance(HapkeParams(theta_bar_deg=0.0), 0.1, 1.0, g, dtype=F64)
    rough = reflectance(HapkeParams(theta_bar_deg=30.0), 0.1, 1.0, g, dtype=F64)
    assert rough < 0.9 * smooth


def test_reciprocity_of_brdf():
    # r / mu0 (the BRDF) is symmetric in incidence and emission, with and without roughness
    mu0, mu, psi, g = _random_geometry(200, seed=5)
    for p in (HapkeParams(), HapkeParams(theta_bar_deg=0.0), HapkeParams(b_c0=0.5, h_c=0.05)):
        fwd = reflectance(p, mu0, mu, g, psi, dtype=F64) / mu0
        back = reflectance(p, mu, mu0, g, psi, dtype=F64) / mu
        np.testing.assert_allclose(fwd, back, rtol=1e-9)


def test_energy_isotropic_conservative_scatterer():
    """Directional-hemispherical reflectance of an isotropic smooth Hapke surface is 1 - gamma H(mu0)."""
    mu_n, mu_w = np.polynomial.legendre.leggauss(64)
    mu_n, mu_w = 0.5 * (mu_n + 1), 0.5 * mu_w
    psi_n, psi_w = np.polynomial.legendre.leggauss(64)
    psi_n, psi_w = 0.5 * math.pi * (psi_n + 1), 0.5 * math.pi * psi_w
    M, P = np.meshgrid(mu_n, psi_n, indexing="ij")
    W = mu_w[:, None] * psi_w[None, :] * 2  # psi in [0, pi] covers half the azimuths
    for w in (0.5, 0.9, 0.999):
        p = HapkeParams(w=w, g=0.0, b_s0=0.0, theta_bar_deg=0.0)
        for mu0 in (0.3, 0.7, 1.0):
            g = _phase_angle(mu0, M, P)
            r = reflectance(p, mu0, M, g, P, dtype=F64)
            albedo = float((r * M * W).sum() / mu0)
            exact = 1 - math.sqrt(1 - w) * numerical_h(w, mu0)[0]
            assert albedo == pytest.approx(exact, rel=0.02)
            assert albedo <= 1.005


def test_lambert_like_brightness_ordering():
    # a bright isotropic surface is brighter under overhead Sun than grazing Sun, at a fixed view
    p = HapkeParams(w=0.9, g=0.0, b_s0=0.0, theta_bar_deg=0.0)
    mu0 = np.array([1.0, 0.8, 0.5, 0.2])
    r = reflectance(p, mu0, 1.0, np.arccos(mu0), dtype=F64)
    assert np.all(np.diff(r) < 0)


# ---- phase function mapping of Table 3 ----

def test_table3_g_maps_to_single_lobe_hg_and_is_normalised():
    p = HapkeParams()
    assert p.two_lobe == (pytest.approx(0.32), 1.0)
    g = np.linspace(0, math.pi, 50)
    np.testing.assert_allclose(phase_function(p, g), [ref_hg(x, -0.32) for x in g], rtol=1e-12)
    # normalised over the sphere; mean scattering cosine (theta = pi - g) equals g = -0.32
    x, wx = np.polynomial.legendre.leggauss(200)  # x = cos(g)
    pg = phase_function(p, np.arccos(x))
    assert 0.5 * float((pg * wx).sum()) == pytest.approx(1.0, rel=1e-6)
    assert 0.5 * float((pg * (-x) * wx).sum()) == pytest.approx(-0.32, abs=1e-6)
    # a genuine two-lobe function is normalised too
    p2 = HapkeParams(phase_b=0.4, phase_c=0.3)
    assert 0.5 * float((phase_function(p2, np.arccos(x)) * wx).sum()) == pytest.approx(1.0, rel=1e-6)


# ---- API behaviour ----

def test_zero_outside_lit_and_visible_hemisphere_and_finite_at_edges():
    p = HapkeParams()
    r = reflectance(p, np.array([-0.2, 0.0, 0.5, 0.5, 1.0, 1e-6]), np.array([0.5, 0.5, -0.1, 0.0, 1.0, 1.0]),
                    np.array([0.5, 0.5, 0.5, 0.5, 0.0, 1.57]), dtype=F64)
    assert r[:4].tolist() == [0.0, 0.0, 0.0, 0.0]
    assert np.all(np.isfinite(r)) and r[4] > 0 and r[5] >= 0
    mu0, mu, psi, g = _random_geometry(10000, seed=6)
    r32 = reflectance(p, mu0.astype(np.float32), mu.astype(np.float32), g.astype(np.float32))
    assert r32.dtype == np.float32 and np.all(r32 > 0) and np.all(np.isfinite(r32))
    np.testing.assert_allclose(r32, reflectance(p, mu0, mu, g, dtype=F64), rtol=2e-4)


def test_psi_derived_from_phase_matches_given_psi():
    mu0, mu, psi, g = _random_geometry(500, seed=7)
    np.testing.assert_allclose(azimuth_from_phase(mu0, mu, g), psi, atol=1e-6)
    p = HapkeParams()
    np.testing.assert_allclose(reflectance(p, mu0, mu, g, dtype=F64),
                               reflectance(p, mu0, mu, g, psi, dtype=F64), rtol=1e-7)


def test_w_offset_is_relative_to_w():
    mu0, mu, psi, g = _random_geometry(50, seed=8)
    a = np.linspace(-0.15, 0.15, 50)
    got = reflectance(HapkeParams(), mu0, mu, g, w_offset=a, dtype=F64)
    want = [reflectance(HapkeParams(w=0.31 * (1 + x)), m0, m, gg, dtype=F64) for x, m0, m, gg in zip(a, mu0, mu, g)]
    np.testing.assert_allclose(got, np.ravel(want), rtol=1e-10)


def test_broadcasting_and_shapes():
    r = reflectance(HapkeParams(), np.full((4, 5), 0.7), 0.6, 0.3)
    assert r.shape == (4, 5)


def test_porosity_factor():
    assert HapkeParams().porosity_factor == 1.0
    phi = 0.41
    x = 1.209 * phi ** (2 / 3)
    assert HapkeParams(filling_factor=phi).porosity_factor == pytest.approx(-math.log(1 - x) / x)
    # K > 1 brightens a porous regolith (Hapke 2008)
    a = reflectance(HapkeParams(filling_factor=phi), 0.8, 0.8, 0.3, dtype=F64)
    b = reflectance(HapkeParams(), 0.8, 0.8, 0.3, dtype=F64)
    assert a > b


def test_coherent_backscatter_peaks_at_zero_phase():
    p = HapkeParams(b_c0=1.0, h_c=0.05)
    q = HapkeParams()
    at0 = reflectance(p, 0.9, 0.9, 0.0, dtype=F64) / reflectance(q, 0.9, 0.9, 0.0, dtype=F64)
    far = reflectance(p, 0.9, 0.9, 1.0, psi_rad=math.pi, dtype=F64) / reflectance(
        q, 0.9, 0.9, 1.0, psi_rad=math.pi, dtype=F64)
    assert at0 == pytest.approx(2.0) and 1.0 < far < 1.05


def test_perturbed_is_deterministic_lognormal_and_clipped():
    p = HapkeParams()
    a = p.perturbed(np.random.default_rng(42))
    b = p.perturbed(np.random.default_rng(42))
    assert a == b and a != p and p.w == 0.31
    draws = [p.perturbed(np.random.default_rng(s)) for s in range(3000)]
    logw = np.log([d.w / p.w for d in draws])
    assert logw.mean() == pytest.approx(0.0, abs=0.04)
    assert logw.var() == pytest.approx(0.2, rel=0.1)
    assert all(d.g < 0 for d in draws)  # a multiplicative factor keeps the backscattering sign
    assert all(0 < d.w < 1 and 0 <= d.theta_bar_deg <= 60 and -0.9 <= d.g <= 0.9 for d in draws)
    wide = [p.perturbed(np.random.default_rng(s), sigma2=5.0) for s in range(300)]
    assert max(d.w for d in wide) == pytest.approx(0.999)


@pytest.mark.parametrize("kw", [dict(w=1.0), dict(h_s=0.0), dict(g=1.0), dict(theta_bar_deg=-1.0),
                                dict(phase_b=0.3), dict(filling_factor=0.9), dict(w=float("nan"))])
def test_bad_parameters_name_the_field(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        HapkeParams(**kw)
