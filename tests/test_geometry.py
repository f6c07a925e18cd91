import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from astrofeat.geometry import Camera, Pose, matrix_to_quat, quat_multiply, quat_to_matrix, rotation_angle_deg


def test_quaternion_matches_scipy_hamilton():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R_ref = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()  # scipy is (x, y, z, w)
        np.testing.assert_allclose(quat_to_matrix(q), R_ref, atol=1e-12)
        q2 = matrix_to_quat(R_ref)
        assert np.allclose(q2, q) or np.allclose(q2, -q)


def test_quat_multiply_composes_rotations():
    rng = np.random.default_rng(1)
    a, b = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 4)))
    np.testing.assert_allclose(quat_to_matrix(quat_multiply(a, b)), quat_to_matrix(a) @ quat_to_matrix(b), atol=1e-12)


def test_look_at_projects_target_to_principal_point_and_up_is_up():
    cam = Camera.from_fov(64, 48, 30.0)
    pose = Pose.look_at(np.array([0, -10.0, 0]), np.zeros(3), up=np.array([0, 0, 1.0]))
    uv = cam.project(pose.to_camera(np.zeros(3)))
    np.testing.assert_allclose(uv, [cam.cx, cam.cy], atol=1e-9)
    up = cam.project(pose.to_camera(np.array([0, 0, 0.5])))
    assert up[1] < cam.cy  # body +z appears towards the top of the image (smaller y)


def test_pixel_rays_reproject_to_pixel_centres():
    cam = Camera(40, 30, 50.0, 52.0, 19.3, 14.1)
    rays = cam.pixel_rays()
    uv = cam.project(rays * 7.0)
    u, v = np.meshgrid(np.arange(40), np.arange(30))
    np.testing.assert_allclose(uv[..., 0], u, atol=1e-9)
    np.testing.assert_allclose(uv[..., 1], v, atol=1e-9)


def test_camera_rejects_bad_intrinsics():
    with pytest.raises(ValueError, match="intrinsics"):
        Camera(10, 10, float("nan"), 1.0, 5, 5)


def test_scaled_camera_keeps_pixel_centre_convention():
    cam = Camera(100, 80, 120.0, 120.0, 49.5, 39.5)
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (50, 40)
    assert half.cx == pytest.approx(24.5) and half.cy == pytest.approx(19.5)


def test_rotation_angle():
    R = Rotation.from_rotvec([0, 0, np.radians(12.5)]).as_matrix()
    assert rotation_angle_deg(R, np.eye(3)) == pytest.approx(12.5)
