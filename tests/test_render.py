"""Renderer, camera presets and pair scenarios: exact geometry on meshes with known answers."""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from astrofeat.geometry import Camera, Pose, angle_between_deg
from astrofeat.world.camera import HAYABUSA_AMICA, NEAR_MSI, TAGCAMS_NAVCAM, make_camera
from astrofeat.world.render import Renderer, hapke, lambert, moller_trumbore
from astrofeat.world.scenario import (LightMix, ScenarioConfig, ScenarioError, eq17_angle, light_label,
                                      pair_difficulty, perturb_light, sample_pair)


def bumpy_body(subdivisions: int = 4, radius: float = 250.0) -> trimesh.Trimesh:
    """A smooth irregular body (closed, star-shaped) for tests."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = m.vertices
    r = radius * (1 + 0.15 * np.sin(3 * v[:, 0]) * np.cos(2 * v[:, 1]) + 0.1 * v[:, 2] ** 2)
    return trimesh.Trimesh(v * r[:, None], m.faces, process=False)


def pixel_grid(camera: Camera) -> np.ndarray:
    u, v = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
    return np.stack([u, v], axis=-1)


# --- cameras ----------------------------------------------------------------------------------

def test_instrument_presets_match_their_kernels():
    # TAGCAMS: 7.64 mm / 2.2 um; the kernel's own OpenCV calibration says 3473.26 px
    assert TAGCAMS_NAVCAM.focal_px == pytest.approx(3473.26, rel=1e-3)
    fx, fy = TAGCAMS_NAVCAM.fov_deg()
    assert fx == pytest.approx(41.0, abs=0.5) and fy == pytest.approx(31.4, abs=0.5)
    # MSI: the addendum states 10428.125 px
    assert NEAR_MSI.focal_px == pytest.approx(10428.125)
    # AMICA: FOV corners (0.006144, 0.006144, 0.1204711614) m in amica31.ti, 5.83 deg square
    assert HAYABUSA_AMICA.fov_deg()[0] == pytest.approx(2 * math.degrees(math.atan(0.006144 / 0.1204711614)), abs=0.05)


def test_scaled_instrument_keeps_angular_pixel_scale():
    native = TAGCAMS_NAVCAM.native
    quarter = TAGCAMS_NAVCAM.camera(648, 486)  # same aspect, /4: pure resize
    assert quarter.fx == pytest.approx(native.fx / 4)
    assert quarter.cx == pytest.approx((native.cx + 0.5) / 4 - 0.5)
    sq = make_camera("tagcams-navcam", 512)  # centre crop 1944 x 1944, then resize
    assert sq.fx == pytest.approx(native.fx * 512 / 1944)
    # the vertical field of view is the detector's full one
    assert 2 * math.degrees(math.atan(256 / sq.fy)) == pytest.approx(TAGCAMS_NAVCAM.fov_deg()[1], rel=1e-6)
    g = make_camera("generic:40", 300, 200)
    assert 2 * math.degrees(math.atan(150 / g.fx)) == pytest.approx(40)
    with pytest.raises(ValueError, match="unknown camera"):
        make_camera("hubble", 64)


# --- geometry ---------------------------------------------------------------------------------

def test_moller_trumbore_hits_known_point():
    v0, v1, v2 = (np.array([[0.0, 0, 5]]), np.array([[1.0, 0, 5]]), np.array([[0.0, 1, 5]]))
    t, u, v = moller_trumbore(np.zeros(3), np.array([[0.2, 0.3, 1.0]]), v0, v1, v2)
    assert t[0] == pytest.approx(5.0) and u[0] == pytest.approx(1.0) and v[0] == pytest.approx(1.5)


def test_xyz_reprojects_to_pixel_centres():
    r = Renderer(bumpy_body())
    cam = make_camera("generic:30", 160, 120)
    rng = np.random.default_rng(3)
    for _ in range(3):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        pose = Pose.look_at(1400 * d, rng.normal(size=3) * 20, rng.normal(size=3))
        f = r.render(cam, pose, d, lambert())
        m = f.mask
        assert 0.1 < m.mean() < 0.9
        uv = cam.project(pose.to_camera(f.xyz[m]))
        assert np.abs(uv - pixel_grid(cam)[m]).max() < 1e-6
        # depth is the camera-frame z of the stored point
        assert np.allclose(f.depth[m], pose.to_camera(f.xyz[m])[:, 2], rtol=1e-6)


def _box_hits(origin: np.ndarray, dirs: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Analytic ray-box (slab) entry points, NaN on a miss."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - origin) / dirs
        t2 = (half - origin) / dirs
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tmax >= tmin) & (tmin > 0)
    p = origin + tmin[:, None] * dirs
    p[~hit] = np.nan
    return p


def test_box_render_matches_analytic_intersection():
    half = np.array([100.0, 60.0, 40.0])
    r = Renderer(trimesh.creation.box(extents=2 * half))
    cam = make_camera("generic:35", 96, 80)
    pose = Pose.look_at([500.0, -320.0, 260.0], [5.0, 3.0, -2.0], [0, 0, 1])
    f = r.render(cam, pose, np.array([1.0, 0.2, 0.5]), lambert())
    dirs = cam.pixel_rays().reshape(-1, 3) @ pose.R
    exact = _box_hits(np.asarray(pose.position), dirs, half).reshape(f.xyz.shape)
    both = f.mask & np.isfinite(exact).all(axis=2)
    # the analytic and rendered silhouettes agree except on grazing edge pixels
    assert (f.mask != np.isfinite(exact).all(axis=2)).sum() <= 0.01 * f.mask.sum()
    assert np.abs(f.xyz[both] - exact[both]).max() < 1e-6


def test_sphere_lit_from_the_side_is_dark_on_the_far_half():
    r = Renderer(trimesh.creation.icosphere(subdivisions=5, radius=100.0))
    cam = make_camera("generic:30", 128)
    pose = Pose.look_at([0, 0, -600.0], [0, 0, 0], [0, -1, 0])
    sun = np.array([1.0, 0, 0])  # perpendicular to the line of sight: phase 90 deg
    f = r.render(cam, pose, sun, lambert())
    x = f.xyz[..., 0]
    far, near = f.mask & (x < -5), f.mask & (x > 5)  # away from a thin terminator band
    assert f.shadow[far].mean() == 1.0
    assert f.shadow[near].mean() == 0.0
    assert np.all(f.radiance[far] == 0) and np.all(f.radiance[near] > 0)
    # Lambert radiance follows the analytic sphere normal
    n = f.xyz[near] / np.linalg.norm(f.xyz[near], axis=1, keepdims=True)
    expect = 0.3 * (n @ sun) / np.pi
    assert np.median(np.abs(f.radiance[near] - expect) / expect) < 0.01
    to_cam = np.asarray(pose.position) - f.xyz[f.mask]
    g = np.degrees(np.arccos(to_cam @ sun / np.linalg.norm(to_cam, axis=1)))
    assert np.abs(f.phase_deg[f.mask] - g).max() < 1e-3


def test_cast_shadow_matches_analytic_occluder():
    big = trimesh.creation.icosphere(subdivisions=5, radius=100.0)
    small = trimesh.creation.icosphere(subdivisions=4, radius=30.0)
    small.apply_translation([0, 0, 160.0])
    r = Renderer(trimesh.util.concatenate([big, small]))
    cam = make_camera("generic:40", 160)
    pose = Pose.look_at([450.0, 0, 600.0], [0, 0, 60], [0, 0, 1])
    sun = np.array([0, 0, 1.0])
    f = r.render(cam, pose, sun, lambert())
    on_big = f.mask & (np.linalg.norm(f.xyz, axis=2) < 101)
    p = f.xyz[on_big]
    # ray p + t sun meets the small sphere iff its closest approach to (0,0,160) is < 30
    c = np.array([0, 0, 160.0])
    t = np.clip((c - p) @ sun, 0, None)
    miss = np.linalg.norm(p + t[:, None] * sun - c, axis=1)
    occluded = (miss < 29.0) & (p[:, 2] > 0)
    free = (miss > 31.0) & (p[:, 2] > 5)  # lit side, clear of the occluder's penumbra band
    assert occluded.sum() > 100
    assert f.shadow[on_big][occluded].mean() > 0.99
    assert f.shadow[on_big][free].mean() < 0.01


def test_hapke_render_and_albedo_offset():
    mesh = bumpy_body(4)
    albedo = 0.1 * np.sign(mesh.vertices[:, 0])
    cam = make_camera("generic:30", 96)
    pose = Pose.look_at([0, 0, -1500.0], [0, 0, 0], [0, -1, 0])
    sun = np.array([0.3, 0.0, -1.0])
    f = Renderer(mesh, albedo).render(cam, pose, sun, hapke())
    plain = Renderer(mesh).render(cam, pose, sun, hapke())
    lit = f.mask & ~f.shadow
    assert np.isfinite(f.radiance).all() and (f.radiance >= 0).all() and f.radiance[lit].min() > 0
    # same geometry, albedo +-10 % on the two sides: brighter on +x, darker on -x, pixel by pixel
    ratio = f.radiance[lit] / plain.radiance[lit]
    x = f.xyz[lit][:, 0]
    assert np.all(ratio[x > 30] > 1.05) and np.all(ratio[x < -30] < 0.95)
    with pytest.raises(ValueError, match="albedo has shape"):
        Renderer(mesh, np.zeros(3))


# --- scenarios --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def scene():
    return Renderer(bumpy_body(4))


def test_pairs_follow_the_scenario_ranges(scene):
    cam = make_camera("tagcams-navcam", 64)
    cfg = ScenarioConfig(view_change_deg=(10, 30), light="eq17")
    rng = np.random.default_rng(0)
    for _ in range(40):
        sc = sample_pair(rng, scene, cam, cfg)
        assert 10 - 1e-6 <= sc.view_change_deg <= 30 + 1e-6
        assert sc.rel_distance <= 0.5 + 1e-9
        assert 0 <= sc.phase1_deg <= 90 and 0 <= sc.phase2_deg <= 90
        assert abs(sc.alpha_deg) <= 45 and abs(sc.beta_deg) <= 180
        # the Sun seen unchanged from camera 2, tilted by alpha, gives the stored phase
        u2 = np.asarray(sc.pose2.position) / np.linalg.norm(sc.pose2.position)
        assert sc.phase2_deg == pytest.approx(angle_between_deg(sc.sun1, u2) + sc.alpha_deg, abs=1e-4)
        # both cameras look at the body and sit outside it
        for pose in (sc.pose1, sc.pose2):
            assert angle_between_deg(pose.boresight_body, -np.asarray(pose.position)) < 1e-4
            assert not scene.contains(np.asarray(pose.position)[None])[0]


def test_first_image_fits_the_body_with_margin(scene):
    cam = make_camera("tagcams-navcam", 96)
    rng = np.random.default_rng(4)
    for _ in range(4):
        sc = sample_pair(rng, scene, cam, ScenarioConfig(fit_margin=0.1, fit_range=(1.0, 1.0)))
        m = scene.render(cam, sc.pose1, sc.sun1, lambert()).mask
        rows, cols = np.nonzero(m)
        # inside a 10 % margin, and touching it on at least one side (no needless distance)
        gap = min(rows.min(), cols.min(), 95 - rows.max(), 95 - cols.max())
        assert 2 <= gap <= 7


def test_eq17_distribution_and_easy_fraction():
    rng = np.random.default_rng(1)
    a = np.array([eq17_angle(rng, 45) for _ in range(20000)])
    b = np.array([eq17_angle(rng, 180) for _ in range(20000)])
    # alpha^2 is uniform on (-45^2, 45^2): P(|alpha| < 20) = 400 / 2025
    assert np.mean(np.abs(a) < 20) == pytest.approx(400 / 2025, abs=0.015)
    assert np.mean(np.abs(b) < 30) == pytest.approx(900 / 32400, abs=0.006)
    easy = np.mean([light_label(x, y) == "easy" for x, y in zip(a, b)])
    assert easy == pytest.approx(400 / 2025 * 900 / 32400, abs=0.003)  # the ~0.5 % of DESIGN.md


def test_perturb_light_alpha_changes_phase_beta_turns_about_axis():
    axis = np.array([0, 0, 1.0])
    sun = np.array([math.sin(0.5), 0, math.cos(0.5)])
    s = perturb_light(sun, axis, 10.0, 0.0)
    assert angle_between_deg(s, axis) == pytest.approx(math.degrees(0.5) + 10)
    s = perturb_light(sun, axis, 0.0, 90.0)
    assert angle_between_deg(s, axis) == pytest.approx(math.degrees(0.5))
    assert math.degrees(math.atan2(s[1], s[0])) == pytest.approx(90)


def test_light_modes(scene):
    cam = make_camera("tagcams-navcam", 64)
    rng = np.random.default_rng(2)
    same = sample_pair(rng, scene, cam, ScenarioConfig(light="same"))
    assert np.allclose(same.sun1, same.sun2) and same.alpha_deg == 0 and same.light_label == "easy"
    for _ in range(10):
        sc = sample_pair(rng, scene, cam, ScenarioConfig(light="easy"))
        assert sc.light_label == "easy" and not np.allclose(sc.sun1, sc.sun2)
    mix = ScenarioConfig(light="mix:same=0.5,eq17=0.5").light_mix
    modes = [mix.choose(rng) for _ in range(2000)]
    assert modes.count("same") / 2000 == pytest.approx(0.5, abs=0.05)
    assert pair_difficulty(10.0, float("nan"), float("nan")) == "easy"
    assert pair_difficulty(10.0, 25.0, 0.0) == "hard"


def test_close_up_and_upright(scene):
    cam = make_camera("tagcams-navcam", 64)
    rng = np.random.default_rng(5)
    cfg = ScenarioConfig(close_up=1.0, upright=True)
    for _ in range(5):
        sc = sample_pair(rng, scene, cam, cfg)
        assert sc.close_up
        assert np.linalg.norm(sc.pose1.position) < 2.5 * scene.radius
        # the target is lit in both images
        face, _, _, _ = scene.cast(np.asarray(sc.pose1.position), sc.pose1.boresight_body[None])
        n = scene.face_normals[face[0]]
        assert sc.sun1 @ n > math.cos(math.radians(80)) - 1e-9 and sc.sun2 @ n > math.cos(math.radians(80)) - 1e-9
        for pose in (sc.pose1, sc.pose2):
            z = pose.R[:, 2]  # body z in the camera frame points up: -y, no x component
            assert abs(z[0]) < 1e-9 and z[1] <= 0


def test_bad_scenarios_stop_with_a_clear_message(scene):
    with pytest.raises(ScenarioError, match="view_change_deg"):
        ScenarioConfig(view_change_deg=(30, 10))
    with pytest.raises(ScenarioError, match="unknown mode 'sun'"):
        LightMix.parse("mix:sun=1")
    with pytest.raises(ScenarioError, match="expected one of"):
        ScenarioConfig(light="bright")
    # phase must stay below 1 deg, yet the same Sun seen 30 deg away has a phase near 30 deg
    cfg = ScenarioConfig(light="same", phase_range_deg=(0, 1), view_change_deg=(30, 30), max_tries=20)
    with pytest.raises(ScenarioError, match="no valid pair in 20 tries"):
        sample_pair(np.random.default_rng(0), scene, make_camera("tagcams-navcam", 64), cfg)
