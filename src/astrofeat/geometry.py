"""Geometry conventions shared by every stage (see docs/conventions.md).

- Camera frame as OpenCV: x right, y down, z forward (boresight).
- Pixel centres at integer coordinates; (0, 0) is the centre of the top-left pixel.
- Rotations are unit quaternions ``(w, x, y, z)``, Hamilton convention. A pose stores ``q_bc``, the
  rotation taking body-frame vectors into the camera frame, and ``position``, the camera centre in the
  body-fixed frame, in metres. A body point ``X`` maps to the camera frame as ``R(q_bc) @ (X - position)``.

Conversions from mission labels and shape files happen at the edges (``data/missions``, ``world/shape``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0) or not np.all(np.isfinite(n)):
        raise ValueError(f"quaternion {q} has zero or non-finite norm")
    return q / n


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` of a unit quaternion ``(w, x, y, z)`` (Hamilton)."""
    w, x, y, z = quat_normalize(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix ``(3, 3)``."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = quat_normalize(np.array(q))
    return q if q[0] >= 0 else -q


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def rotation_angle_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    """Angle of the rotation ``R1 @ R2.T`` in degrees (orientation error between two rotations)."""
    c = (np.trace(np.asarray(R1) @ np.asarray(R2).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def angle_between_deg(u: np.ndarray, v: np.ndarray) -> float:
    u = np.asarray(u, float)
    v = np.asarray(v, float)
    c = np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics. ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels (pixel-centre convention)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in vals) or self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"camera intrinsics must be finite with fx, fy > 0, got {vals}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @classmethod
    def from_fov(cls, width: int, height: int, fov_x_deg: float) -> "Camera":
        fx = (width / 2.0) / np.tan(np.radians(fov_x_deg) / 2.0)
        return cls(width, height, fx, fx, (width - 1) / 2.0, (height - 1) / 2.0)

    def scaled(self, sx: float, sy: float | None = None) -> "Camera":
        """Intrinsics after resizing the image by ``sx`` (and ``sy``), keeping pixel-centre convention."""
        sy = sx if sy is None else sy
        return Camera(
            int(round(self.width * sx)), int(round(self.height * sy)), self.fx * sx, self.fy * sy,
            (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
        )

    def pixel_rays(self) -> np.ndarray:
        """Unit ray directions in the camera frame for every pixel centre, ``(H, W, 3)`` float64."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates ``(..., 2)`` of camera-frame points ``(..., 3)``; NaN behind the camera."""
        p = np.asarray(p_cam, dtype=np.float64)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = self.fx * p[..., 0] / z + self.cx
            y = self.fy * p[..., 1] / z + self.cy
        out = np.stack([x, y], axis=-1)
        out[~(z > 0)] = np.nan
        return out


@dataclass(frozen=True)
class Pose:
    """Camera pose: ``q_bc`` (w, x, y, z) rotates body-frame vectors into the camera frame;
    ``position`` is the camera centre in the body frame, metres."""

    q_bc: tuple[float, float, float, float]
    position: tuple[float, float, float]

    @property
    def R(self) -> np.ndarray:
        return quat_to_matrix(np.asarray(self.q_bc))

    @property
    def boresight_body(self) -> np.ndarray:
        """The camera +z axis expressed in the body frame."""
        return self.R[2]

    @classmethod
    def from_matrix(cls, R_bc: np.ndarray, position: np.ndarray) -> "Pose":
        return cls(tuple(matrix_to_quat(R_bc)), tuple(float(v) for v in position))

    @classmethod
    def look_at(cls, position: np.ndarray, target: np.ndarray, up: np.ndarray) -> "Pose":
        """Camera at ``position`` looking at ``target`` with image-up (−y) towards ``up`` (body frame)."""
        position = np.asarray(position, float)
        z = np.asarray(target, float) - position
        z /= np.linalg.norm(z)
        y = -(np.asarray(up, float) - np.dot(up, z) * z)
        if np.linalg.norm(y) < 1e-9:
            raise ValueError("look_at: up vector is parallel to the viewing direction")
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        return cls.from_matrix(np.stack([x, y, z]), position)

    def to_camera(self, x_body: np.ndarray) -> np.ndarray:
        """Body-frame points ``(..., 3)`` into the camera frame."""
        return (np.asarray(x_body, np.float64) - np.asarray(self.position)) @ self.R.T
