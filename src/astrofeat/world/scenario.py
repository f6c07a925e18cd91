"""Pair scenarios of the synthetic world: two camera poses and two Sun directions (sec. IV-B, IV-C).

First image: a random attitude (camera direction uniform on the sphere, random roll) at a distance
where the whole body (its convex hull) fits the image with a margin, or optionally a surface
close-up; the Sun at a phase angle in 0-90 deg (direction uniform over that cap).

Second image: the camera swings about the same target point by the viewpoint change (10-30 deg by
default, sec. IV-B) and changes its distance within +-50 %; the light is perturbed by eq. 17:

    alpha^2 ~ U(-alpha_max^2, alpha_max^2),  beta^2 ~ U(-beta_max^2, beta_max^2)

read as ``alpha = sign(u) sqrt(|u|)`` with ``u`` uniform, so small angles are rarer. ``alpha`` tilts the
Sun away from (or towards) the camera axis of image 2, changing only the phase angle; ``beta`` turns
it about that axis. Both act on the Sun direction that image 2 would see unchanged; alpha is
redrawn when the phase leaves 0-90 deg. Light modes: ``eq17``; ``same`` (no light change);
``easy`` (eq. 17 restricted to ``|alpha| < 20``, ``|beta| < 30`` deg, which eq. 17 itself yields for
only ~0.5 % of pairs); or a mix such as ``mix:same=0.3,easy=0.3,eq17=0.4``.

Labels (sec. V-B): a synthetic pair is *easy* when ``|alpha| < 20`` and ``|beta| < 30`` deg, a real pair
when its viewpoint change is below 15 deg; both labels are kept.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from astrofeat.geometry import Camera, Pose, angle_between_deg

LIGHT_MODES = ("eq17", "same", "easy")
EASY_ALPHA_DEG = 20.0  # sec. V-B
EASY_BETA_DEG = 30.0
EASY_VIEW_DEG = 15.0


class ScenarioError(ValueError):
    """A scenario configuration that is invalid or cannot produce a pair."""


@dataclass(frozen=True)
class LightMix:
    """Probabilities of the light modes; parse ``eq17``, ``same``, ``easy`` or ``mix:a=p,b=q,...``."""

    weights: tuple[tuple[str, float], ...]

    @classmethod
    def parse(cls, spec: str) -> "LightMix":
        spec = spec.strip()
        if spec in LIGHT_MODES:
            return cls(((spec, 1.0),))
        if not spec.startswith("mix:"):
            raise ScenarioError(f"light {spec!r}: expected one of {LIGHT_MODES} or mix:same=0.3,easy=0.3,eq17=0.4")
        out: dict[str, float] = {}
        for part in spec[4:].split(","):
            name, _, val = part.partition("=")
            name = name.strip()
            if name not in LIGHT_MODES:
                raise ScenarioError(f"light {spec!r}: unknown mode {name!r}; modes are {LIGHT_MODES}")
            try:
                p = float(val)
            except ValueError:
                raise ScenarioError(f"light {spec!r}: weight of {name!r} is {val!r}, expected a number") from None
            if not p >= 0:
                raise ScenarioError(f"light {spec!r}: weight of {name!r} must be >= 0")
            out[name] = out.get(name, 0.0) + p
        total = sum(out.values())
        if total <= 0:
            raise ScenarioError(f"light {spec!r}: weights sum to 0")
        return cls(tuple((k, v / total) for k, v in out.items()))

    def choose(self, rng: np.random.Generator) -> str:
        names = [k for k, _ in self.weights]
        # always one draw, so the random stream stays aligned whatever the mix
        u = rng.random()
        acc = 0.0
        for name, p in self.weights:
            acc += p
            if u < acc:
                return name
        return names[-1]


@dataclass
class ScenarioConfig:
    """How pairs are sampled. Angles in degrees.

    view_change_deg: range of the angle between the two boresights (sec. IV-B: 10-30).
    distance_change: the second camera's distance to the target is ``d1 (1 + U(-x, x))`` (0.5).
    light: light mode or mix (see module docstring).
    alpha_max_deg, beta_max_deg: eq. 17 limits (45, 180).
    phase_range_deg: allowed phase angle of both images at the target (0-90).
    fit_margin: the whole body stays inside ``1 - fit_margin`` of the image half-size, each side.
    fit_range: first-image distance as a multiple of the smallest fitting distance.
    close_up: probability that the first image is a surface close-up instead of the whole body.
    close_up_altitude: close-up camera height above the target point, in body radii.
    close_up_tilt_deg: largest angle between the close-up viewing direction and the surface normal.
    close_up_max_incidence_deg: largest Sun incidence angle at a close-up's target, both images.
    roll_change_deg: largest extra roll of camera 2 about its boresight.
    upright: roll both cameras so the body +z axis points up in the image (sec. IV-B rotation,
        done exactly in the render instead of by warping).
    max_tries: attempts before a configuration is declared impossible.
    """

    view_change_deg: tuple[float, float] = (10.0, 30.0)
    distance_change: float = 0.5
    light: str = "eq17"
    alpha_max_deg: float = 45.0
    beta_max_deg: float = 180.0
    phase_range_deg: tuple[float, float] = (0.0, 90.0)
    fit_margin: float = 0.1
    fit_range: tuple[float, float] = (1.0, 1.25)
    close_up: float = 0.0
    close_up_altitude: tuple[float, float] = (0.3, 1.0)
    close_up_tilt_deg: float = 30.0
    close_up_max_incidence_deg: float = 80.0
    roll_change_deg: float = 0.0
    upright: bool = False
    max_tries: int = 200

    def __post_init__(self) -> None:
        self.view_change_deg = tuple(float(v) for v in self.view_change_deg)
        self.phase_range_deg = tuple(float(v) for v in self.phase_range_deg)
        self.fit_range = tuple(float(v) for v in self.fit_range)
        self.close_up_altitude = tuple(float(v) for v in self.close_up_altitude)

        def need(ok: bool, what: str) -> None:
            if not ok:
                raise ScenarioError(f"scenario: {what}")

        lo, hi = self.view_change_deg
        need(len(self.view_change_deg) == 2 and 0 <= lo <= hi < 180,
             f"view_change_deg {self.view_change_deg} must be (lo, hi) with 0 <= lo <= hi < 180")
        need(0 <= self.distance_change < 1, f"distance_change {self.distance_change} must be in [0, 1)")
        p0, p1 = self.phase_range_deg
        need(0 <= p0 < p1 <= 180, f"phase_range_deg {self.phase_range_deg} must satisfy 0 <= lo < hi <= 180")
        need(0 < self.alpha_max_deg <= 180, f"alpha_max_deg {self.alpha_max_deg} must be in (0, 180]")
        need(0 <= self.beta_max_deg <= 180, f"beta_max_deg {self.beta_max_deg} must be in [0, 180]")
        need(0 <= self.fit_margin < 1, f"fit_margin {self.fit_margin} must be in [0, 1)")
        need(0 < self.fit_range[0] <= self.fit_range[1], f"fit_range {self.fit_range} must be 0 < lo <= hi")
        need(0 <= self.close_up <= 1, f"close_up {self.close_up} is a probability in [0, 1]")
        a0, a1 = self.close_up_altitude
        need(0 < a0 <= a1, f"close_up_altitude {self.close_up_altitude} must be 0 < lo <= hi (body radii)")
        need(0 <= self.close_up_tilt_deg < 90, f"close_up_tilt_deg {self.close_up_tilt_deg} must be in [0, 90)")
        need(0 < self.close_up_max_incidence_deg <= 90,
             f"close_up_max_incidence_deg {self.close_up_max_incidence_deg} must be in (0, 90]")
        need(0 <= self.roll_change_deg <= 180, f"roll_change_deg {self.roll_change_deg} must be in [0, 180]")
        need(self.max_tries >= 1, f"max_tries {self.max_tries} must be >= 1")
        self.light_mix = LightMix.parse(self.light)


@dataclass
class PairScenario:
    """Two views of one body: poses, Sun directions (unit, body frame) and what changed."""

    pose1: Pose
    pose2: Pose
    sun1: np.ndarray
    sun2: np.ndarray
    target: np.ndarray
    light_mode: str
    close_up: bool
    view_change_deg: float
    alpha_deg: float
    beta_deg: float
    rel_distance: float
    phase1_deg: float
    phase2_deg: float
    tries: int = 1
    extra: dict = field(default_factory=dict)

    @property
    def light_label(self) -> str:
        """``easy`` when ``|alpha| < 20`` and ``|beta| < 30`` deg (sec. V-B, synthetic pairs)."""
        return light_label(self.alpha_deg, self.beta_deg)

    @property
    def view_label(self) -> str:
        """``easy`` when the viewpoint change is below 15 deg (sec. V-B, real pairs)."""
        return "easy" if abs(self.view_change_deg) < EASY_VIEW_DEG else "hard"

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("pose1", "pose2"):
            p = getattr(self, k)
            d[k] = {"q_bc": [float(v) for v in p.q_bc], "position": [float(v) for v in p.position]}
        for k in ("sun1", "sun2", "target"):
            d[k] = [float(v) for v in getattr(self, k)]
        d["light_label"] = self.light_label
        d["view_label"] = self.view_label
        return d


def light_label(alpha_deg: float, beta_deg: float) -> str:
    """Sec. V-B label of a synthetic pair from its eq. 17 angles (NaN counts as unknown: hard)."""
    return "easy" if abs(alpha_deg) < EASY_ALPHA_DEG and abs(beta_deg) < EASY_BETA_DEG else "hard"


def pair_difficulty(view_change_deg: float, alpha_deg: float, beta_deg: float) -> str:
    """Sec. V-B label from a ``pairs.csv`` row: the light rule when the light change is known
    (synthetic pairs), else the viewpoint rule (real pairs)."""
    if math.isfinite(alpha_deg) and math.isfinite(beta_deg):
        return light_label(alpha_deg, beta_deg)
    return "easy" if abs(view_change_deg) < EASY_VIEW_DEG else "hard"


# --- small rotation helpers --------------------------------------------------------------------

def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    while True:
        v = rng.normal(size=3)
        n = np.linalg.norm(v)
        if n > 1e-9:
            return v / n


def _perpendicular(u: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
    """A unit vector perpendicular to ``u``; random azimuth when ``rng`` is given."""
    a = np.eye(3)[int(np.argmin(np.abs(u)))]
    e1 = _unit(np.cross(u, a))
    if rng is None:
        return e1
    e2 = np.cross(u, e1)
    phi = rng.uniform(0, 2 * np.pi)
    return np.cos(phi) * e1 + np.sin(phi) * e2


def rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` of ``angle_rad`` about the unit ``axis`` (right hand, Rodrigues)."""
    k = _unit(np.asarray(axis, np.float64))
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle_rad) * K + (1 - math.cos(angle_rad)) * K @ K


def _roll(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _upright(R_bc: np.ndarray) -> np.ndarray:
    """Roll a camera about its boresight so the body +z axis points up (-y) in the image."""
    zc = R_bc[:, 2]
    if math.hypot(zc[0], zc[1]) < 1e-9:
        return R_bc
    return _roll(-math.pi / 2 - math.atan2(zc[1], zc[0])) @ R_bc


def eq17_angle(rng: np.random.Generator, max_deg: float) -> float:
    """One angle of eq. 17: ``sign(u) sqrt(|u|)`` with ``u ~ U(-max^2, max^2)``, degrees."""
    u = rng.uniform(-max_deg ** 2, max_deg ** 2)
    return float(math.copysign(math.sqrt(abs(u)), u))


def sun_in_cap(rng: np.random.Generator, axis: np.ndarray, phase_range_deg: tuple[float, float]) -> np.ndarray:
    """A Sun direction uniform on the part of the sphere at angle ``phase_range_deg`` from ``axis``."""
    c_hi, c_lo = (math.cos(math.radians(a)) for a in phase_range_deg)
    phase = math.acos(rng.uniform(c_lo, c_hi))
    return rotation_about(_perpendicular(axis, rng), phase) @ axis


def perturb_light(sun: np.ndarray, axis: np.ndarray, alpha_deg: float, beta_deg: float) -> np.ndarray:
    """Eq. 17: tilt ``sun`` away from the camera ``axis`` (unit, surface -> camera) by ``alpha`` and
    turn it about the axis by ``beta``; the phase becomes ``angle(sun, axis) + alpha``."""
    theta0 = math.acos(float(np.clip(sun @ axis, -1.0, 1.0)))
    perp = sun - (sun @ axis) * axis
    e1 = _unit(perp) if np.linalg.norm(perp) > 1e-9 else _perpendicular(axis)
    e2 = np.cross(axis, e1)
    th = theta0 + math.radians(alpha_deg)
    b = math.radians(beta_deg)
    return _unit(math.cos(th) * axis + math.sin(th) * (math.cos(b) * e1 + math.sin(b) * e2))


# --- sampling ----------------------------------------------------------------------------------

def fit_distance(points: np.ndarray, target: np.ndarray, R_bc: np.ndarray, camera: Camera, margin: float) -> float:
    """Smallest distance from ``target`` along the boresight at which every point ``(N, 3)`` (e.g.
    the body's convex hull) projects inside the image, keeping ``margin`` of the half-size free on
    each side (a camera with rotation ``R_bc`` looking at ``target``)."""
    p = (np.asarray(points, np.float64) - target) @ R_bc.T  # camera-frame offsets from the target
    s = 1.0 - margin
    # free room from the principal point to each image edge, as tangents
    tl = s * (camera.cx + 0.5) / camera.fx
    tr = s * (camera.width - 0.5 - camera.cx) / camera.fx
    tt = s * (camera.cy + 0.5) / camera.fy
    tb = s * (camera.height - 0.5 - camera.cy) / camera.fy
    # x / (z + d) <= t  <=>  d >= x / t - z, per side
    need = np.maximum.reduce([p[:, 0] / tr, -p[:, 0] / tl, p[:, 1] / tb, -p[:, 1] / tt]) - p[:, 2]
    # and every point in front of the camera
    return float(max(need.max(), 1.01 * (-p[:, 2]).max()))


def _first_view(rng, scene, camera: Camera, cfg: ScenarioConfig):
    """``(target, u1, d1, close_up, target_face)``, or None to redraw: the camera sits at
    ``target + d1 u1`` looking at ``target`` (``target_face`` is -1 unless a close-up)."""
    if rng.random() < cfg.close_up:
        d = _random_unit(rng)
        face, t, _, _ = scene.cast(3.0 * scene.radius * d, -d[None, :])
        if face[0] < 0:
            return None
        target = 3.0 * scene.radius * d - t[0] * d
        n = scene.face_normals[face[0]]
        tilt = math.radians(rng.uniform(0, cfg.close_up_tilt_deg))
        u1 = rotation_about(_perpendicular(n, rng), tilt) @ n
        d1 = scene.radius * rng.uniform(*cfg.close_up_altitude)
        return target, u1, d1, True, int(face[0])
    return np.zeros(3), _random_unit(rng), None, False, -1


def _pose_looking(target: np.ndarray, u: np.ndarray, dist: float, R_bc: np.ndarray) -> Pose:
    return Pose.from_matrix(R_bc, target + dist * u)


def _camera_ok(scene, pose: Pose, target: np.ndarray, target_face: int) -> bool:
    """The camera is outside the body and (for close-ups) sees the target point."""
    pos = np.asarray(pose.position)
    if np.linalg.norm(pos) <= scene.radius:
        if scene.contains(pos[None, :])[0]:
            return False
    if target_face >= 0:
        return bool(scene.visible_from(target[None, :], np.array([target_face]), pos)[0])
    return True


def sample_pair(rng: np.random.Generator, scene, camera: Camera, cfg: ScenarioConfig) -> PairScenario:
    """Draw one pair scenario for ``scene`` (a :class:`astrofeat.world.render.Renderer`: ``radius``,
    ``hull_vertices``, ``cast``, ``contains``, ``visible_from``, ``face_normals``) seen through ``camera``.

    Resamples when a camera would sit inside the body, a close-up target is hidden, or no light
    perturbation keeps the phase in range; raises :class:`ScenarioError` after ``cfg.max_tries``.
    """
    p_lo, p_hi = cfg.phase_range_deg
    mode = cfg.light_mix.choose(rng)
    for attempt in range(1, cfg.max_tries + 1):
        first = _first_view(rng, scene, camera, cfg)
        if first is None:
            continue
        target, u1, d1, close, tface = first
        # random attitude: a random roll about the boresight -u1
        b1 = -u1
        x = _perpendicular(b1, rng)
        R1 = np.stack([x, np.cross(b1, x), b1])
        if cfg.upright:
            R1 = _upright(R1)
        if d1 is None:  # the whole body in view, with a margin
            d1 = fit_distance(scene.hull_vertices, target, R1, camera, cfg.fit_margin) * rng.uniform(*cfg.fit_range)
        pose1 = _pose_looking(target, u1, d1, R1)
        if not _camera_ok(scene, pose1, target, tface):
            continue
        # a close-up needs the Sun above the target's horizon, not only a phase in range
        n_target = scene.face_normals[tface] if close else None
        cos_i_min = math.cos(math.radians(cfg.close_up_max_incidence_deg))
        for _ in range(64):
            sun1 = sun_in_cap(rng, u1, cfg.phase_range_deg)
            if n_target is None or sun1 @ n_target >= cos_i_min:
                break
        else:
            continue

        vc = math.radians(rng.uniform(*cfg.view_change_deg))
        Q = rotation_about(_perpendicular(u1, rng), vc)
        u2 = Q @ u1
        d2 = d1 * (1.0 + rng.uniform(-cfg.distance_change, cfg.distance_change))
        R2 = R1 @ Q.T
        if cfg.roll_change_deg > 0:
            R2 = _roll(math.radians(rng.uniform(-cfg.roll_change_deg, cfg.roll_change_deg))) @ R2
        if cfg.upright:
            R2 = _upright(R2)
        pose2 = _pose_looking(target, u2, d2, R2)
        if not _camera_ok(scene, pose2, target, tface):
            continue

        phase_same = angle_between_deg(sun1, u2)
        if mode == "same":
            if not p_lo <= phase_same <= p_hi:
                continue
            alpha = beta = 0.0
            sun2 = sun1.copy()
        else:
            amax, bmax = ((cfg.alpha_max_deg, cfg.beta_max_deg) if mode == "eq17"
                          else (min(cfg.alpha_max_deg, EASY_ALPHA_DEG), min(cfg.beta_max_deg, EASY_BETA_DEG)))
            beta = eq17_angle(rng, bmax)
            sun2 = None
            for _ in range(64):
                alpha = eq17_angle(rng, amax)
                if mode == "easy" and not (abs(alpha) < EASY_ALPHA_DEG and abs(beta) < EASY_BETA_DEG):
                    continue
                if p_lo <= phase_same + alpha <= p_hi:
                    sun2 = perturb_light(sun1, u2, alpha, beta)
                    break
            if sun2 is None:
                continue
        if n_target is not None and sun2 @ n_target < cos_i_min:
            continue
        pos1, pos2 = np.asarray(pose1.position), np.asarray(pose2.position)
        r1, r2 = np.linalg.norm(pos1), np.linalg.norm(pos2)
        return PairScenario(
            pose1=pose1, pose2=pose2, sun1=sun1, sun2=sun2, target=target, light_mode=mode,
            close_up=close, view_change_deg=angle_between_deg(pose1.boresight_body, pose2.boresight_body),
            alpha_deg=float(alpha), beta_deg=float(beta), rel_distance=float(abs(r2 - r1) / r1),
            phase1_deg=angle_between_deg(sun1, u1), phase2_deg=angle_between_deg(sun2, u2), tries=attempt,
        )
    raise ScenarioError(
        f"scenario: no valid pair in {cfg.max_tries} tries (light={cfg.light!r} mode {mode!r}, "
        f"view_change_deg={cfg.view_change_deg}, phase_range_deg={cfg.phase_range_deg}, "
        f"close_up={cfg.close_up}, distance_change={cfg.distance_change}); this configuration cannot "
        f"produce pairs for body {getattr(scene, 'name', '') or '?'}")
