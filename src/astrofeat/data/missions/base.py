"""The common result of every mission reader and the conversions all of them share.

Every reader returns a :class:`MissionImage` in the project's conventions (``geometry.py``): the
image array is oriented so that ``camera`` and ``pose`` describe it as an OpenCV pinhole camera
(x right = increasing column, y down = increasing row, z = boresight), ``pose.q_bc`` rotates
body-fixed vectors into that camera frame, ``pose.position`` is the camera centre in the body-fixed
frame in metres, ``sun`` a unit vector towards the Sun in the body frame. Mission conventions (SPICE
quaternions, ISIS focal-plane axes, kilometres, 1-based pixels) are converted in the readers.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from astrofeat.geometry import Camera, Pose


class MissionReadError(ValueError):
    """A mission file that cannot be read; names the file, the keyword (or part) and the problem.

    ``reason`` is a short category for batch summaries: ``truncated``, ``size-mismatch``,
    ``missing-keyword``, ``bad-value``, ``unsupported``, ``unreadable``.
    """

    def __init__(self, path: str | Path, keyword: str, problem: str, reason: str = "bad-value"):
        self.path = Path(path)
        self.keyword = keyword
        self.problem = problem
        self.reason = reason
        super().__init__(f"{self.path}: {keyword}: {problem}")


@dataclass(frozen=True)
class OpenCVDistortion:
    """OpenCV radial-tangential lens distortion ``(k1, k2, p1, p2, k3)`` for the pixel coordinates of
    the :class:`MissionImage` it belongs to (its ``camera.K`` is the camera matrix)."""

    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    @property
    def coefficients(self) -> np.ndarray:
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], np.float64)

    def flipped_rows(self) -> "OpenCVDistortion":
        """The same lens seen through an image whose rows were reversed (y -> -y): p1 changes sign."""
        return replace(self, p1=-self.p1)

    def undistort_points(self, camera: Camera, pixels: np.ndarray) -> np.ndarray:
        """Ideal pinhole pixel positions ``(N, 2)`` of distorted pixel positions ``(N, 2)``."""
        import cv2

        pts = np.asarray(pixels, np.float64).reshape(-1, 1, 2)
        out = cv2.undistortPoints(pts, camera.K, self.coefficients, P=camera.K)
        return out.reshape(-1, 2)

    def undistort_image(self, camera: Camera, image: np.ndarray) -> np.ndarray:
        """Resample ``image (H, W)`` onto the ideal pinhole ``camera`` (bilinear; NaN outside)."""
        import cv2

        map_x, map_y = cv2.initUndistortRectifyMap(camera.K, self.coefficients, None, camera.K,
                                                   (camera.width, camera.height), cv2.CV_32FC1)
        img = np.asarray(image, np.float32)
        return cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)


@dataclass
class MissionImage:
    """One mission frame (or pose-only product) in project conventions.

    image: ``(H, W)`` float32 in the product's own units (DN, I/F), NaN where the product flags no
    data; None for pose-only products. camera: pinhole intrinsics of ``image`` (distortion, if any,
    in ``distortion``). pose: None when the product has no usable pose. sun: unit vector towards the
    Sun, body frame. time: UTC ISO string; et: TDB seconds past J2000 when known. backplanes: per-pixel
    geometry the product carries (``xyz (H, W, 3)`` body-fixed metres), else None. extra: anything
    else worth keeping (landmarks, sensor type, notes on conversions made).
    """

    id: str
    image: np.ndarray | None
    camera: Camera
    pose: Pose | None
    sun: np.ndarray | None
    body: str
    instrument: str
    source: Path
    time: str = ""
    et: float | None = None
    distortion: OpenCVDistortion | None = None
    backplanes: dict | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.image is not None:
            img = np.asarray(self.image)
            if img.ndim != 2:
                raise MissionReadError(self.source, "image", f"expected a 2-D image, got shape {img.shape}", "unsupported")
            if img.shape != (self.camera.height, self.camera.width):
                raise MissionReadError(self.source, "image", f"image is {img.shape[1]}x{img.shape[0]} but the camera is "
                                       f"{self.camera.width}x{self.camera.height}", "size-mismatch")
            self.image = img.astype(np.float32, copy=False)
        if self.sun is not None:
            s = np.asarray(self.sun, np.float64)
            self.sun = s / np.linalg.norm(s)

    @property
    def phase_deg(self) -> float:
        """Sun-body-camera angle at the body centre, degrees (NaN without pose or sun)."""
        if self.pose is None or self.sun is None:
            return float("nan")
        p = np.asarray(self.pose.position, float)
        c = float(np.dot(self.sun, p) / np.linalg.norm(p))
        return float(np.degrees(np.arccos(np.clip(c, -1, 1))))

    def undistorted(self) -> "MissionImage":
        """This frame resampled onto its ideal pinhole camera (a no-op without distortion)."""
        if self.distortion is None or self.image is None:
            return self
        img = self.distortion.undistort_image(self.camera, self.image)
        extra = dict(self.extra, undistorted=True)
        return replace(self, image=img, distortion=None, extra=extra)


@lru_cache(maxsize=64)
def parse_pvl(text: str):
    """``pvl.loads(text)``, cached by content: pvl's pure-Python parser takes about a second per
    ISIS label, and the same label is often read twice (product listing, then reading). The result
    is shared: treat it as read-only."""
    import warnings

    import pvl

    with warnings.catch_warnings():  # pvl warns about its own deprecated Units class while parsing
        warnings.simplefilter("ignore", PendingDeprecationWarning)
        return pvl.loads(text)


def require(mapping, key: str, path: str | Path, where: str = ""):
    """``mapping[key]`` or a :class:`MissionReadError` naming the file and keyword."""
    try:
        value = mapping[key]
    except (KeyError, TypeError, IndexError):
        raise MissionReadError(path, f"{where}{key}", "missing keyword", "missing-keyword") from None
    return value


def unit(v) -> float:
    """Plain float of a pvl Quantity or number."""
    return float(getattr(v, "value", v))


def flip_rows_camera(camera: Camera) -> Camera:
    """Intrinsics of the same camera after the image rows were reversed (pixel-centre convention)."""
    return Camera(camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.height - 1 - camera.cy)


def pose_from_j2000(cam_from_j2000: np.ndarray, body_from_j2000: np.ndarray, camera_position_j2000_km: np.ndarray) -> Pose:
    """:class:`Pose` from SPICE-style rotations and the body-to-camera vector.

    cam_from_j2000: (3, 3) J2000 -> OpenCV camera frame. body_from_j2000: (3, 3) J2000 -> body-fixed.
    camera_position_j2000_km: (3,) camera position relative to the body centre, J2000, km.
    """
    R_bc = np.asarray(cam_from_j2000, float) @ np.asarray(body_from_j2000, float).T
    position_m = np.asarray(body_from_j2000, float) @ np.asarray(camera_position_j2000_km, float) * 1000.0
    # re-orthonormalise: label matrices carry ~1e-10 rounding
    u, _, vt = np.linalg.svd(R_bc)
    return Pose.from_matrix(u @ vt, position_m)


def camera_axes_from_focal_plane(transx, transy, z_sign: float = 1.0) -> tuple[np.ndarray, bool]:
    """The OpenCV camera frame in an ISIS instrument frame, from the ISIS pixel -> focal-plane map.

    ISIS maps detector (sample, line) to focal-plane mm as ``x = TRANSX . (1, s, l)``, ``y = TRANSY .
    (1, s, l)`` and looks along ``(x, y, z_sign * f)`` in the instrument frame. Increasing sample is
    the camera x axis, increasing line the camera y axis. Returns ``(R, rows_flipped)``: ``R`` (3, 3)
    takes instrument vectors into the camera frame of the image whose rows were reversed when
    ``rows_flipped`` (needed when sample, line and boresight form a left-handed set: the stored image
    is a mirror view, as for NEAR MSI, TAGCAMS and MapCam cubes).
    """
    tx = np.asarray(transx, float)
    ty = np.asarray(transy, float)
    ax_s = np.array([tx[1], ty[1], 0.0])
    ax_l = np.array([tx[2], ty[2], 0.0])
    if np.linalg.norm(ax_s) == 0 or np.linalg.norm(ax_l) == 0:
        raise ValueError(f"TRANSX {list(tx)} / TRANSY {list(ty)} do not map both pixel axes")
    ax_s /= np.linalg.norm(ax_s)
    ax_l /= np.linalg.norm(ax_l)
    z = np.array([0.0, 0.0, 1.0 if z_sign >= 0 else -1.0])
    flipped = bool(np.dot(np.cross(ax_s, ax_l), z) < 0)
    if flipped:
        ax_l = -ax_l
    return np.stack([ax_s, ax_l, z]), flipped
