"""dnact_rl.geometry: quaternion round trips, pose inverse, slerp endpoints, one-pose == batched forms."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dnact_rl import geometry as g


def _quats(n: int, seed: int = 0) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_quat(scalar_first=True)  # wxyz


def _poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.uniform(-1, 1, (n, 3)), _quats(n, seed)], axis=1)


def test_quaternion_matrix_round_trip_is_the_canonical_quaternion():
    q = _quats(500)
    m = g.quaternion_to_matrix(q)
    back = g.matrix_to_quaternion(m)
    np.testing.assert_allclose(back, g.canonical_quaternion(q), atol=1e-12)
    assert (back[:, 0] >= 0).all()
    # the matrix is SciPy's (wxyz read correctly) and a rotation
    np.testing.assert_allclose(m, Rotation.from_quat(q, scalar_first=True).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-12)


def test_one_pose_matrix_equals_the_batched_one_and_ignores_scale_and_sign():
    for q in _quats(50, seed=1):
        np.testing.assert_allclose(g.quat_to_matrix(q), g.quaternion_to_matrix(q), atol=1e-15)
        np.testing.assert_allclose(g.quat_to_matrix(-3.0 * q), g.quat_to_matrix(q), atol=1e-12)
    t = torch.as_tensor(_quats(8, seed=2))
    assert isinstance(g.quaternion_to_matrix(t), torch.Tensor)
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        g.quat_to_matrix(np.zeros(3))


def test_quat_multiply_composes_rotations_and_conjugate_inverts():
    a, b = _quats(100, seed=3), _quats(100, seed=4)
    ab = g.quat_multiply(a, b)
    np.testing.assert_allclose(g.quaternion_to_matrix(ab), g.quaternion_to_matrix(a) @ g.quaternion_to_matrix(b), atol=1e-12)
    identity = g.quat_multiply(a, g.quat_conjugate(a))
    np.testing.assert_allclose(np.abs(identity), np.tile([1.0, 0, 0, 0], (100, 1)), atol=1e-12)


def test_pose_inverse_composes_to_identity_both_ways():
    for pose in _poses(50, seed=5):
        for composed in (g.pose_multiply(pose, g.pose_inverse(pose)), g.pose_multiply(g.pose_inverse(pose), pose)):
            np.testing.assert_allclose(composed[:3], 0.0, atol=1e-12)
            assert g.rotation_angle(composed[3:], [1.0, 0, 0, 0]) < 1e-6


def test_pose_multiply_matches_homogeneous_matrices_and_local_world_round_trip():
    a, b = _poses(2, seed=6)
    ab = g.pose_multiply(a, b)
    np.testing.assert_allclose(g.pose_matrix(ab[:3], ab[3:]), g.pose_matrix(a[:3], a[3:]) @ g.pose_matrix(b[:3], b[3:]), atol=1e-12)
    point = np.array([0.3, -0.2, 0.5])
    np.testing.assert_allclose(g.world_to_local(a[:3], a[3:], g.local_to_world(a[:3], a[3:], point)), point, atol=1e-12)


def test_carried_tcp_target_moves_the_held_object_onto_the_target():
    obj, tcp, target = _poses(3, seed=7)
    p, q = g.carried_tcp_target((obj[:3], obj[3:]), (tcp[:3], tcp[3:]), (target[:3], target[3:]))
    # the object keeps its pose relative to the TCP: T_obj' = T_tcp' · T_tcp⁻¹ · T_obj
    moved = g.pose_multiply(np.concatenate([p, q]), g.pose_multiply(g.pose_inverse(tcp), obj))
    np.testing.assert_allclose(moved[:3], target[:3], atol=1e-12)
    assert g.rotation_angle(moved[3:], target[3:]) < 1e-6


def test_slerp_hits_its_endpoints_and_halves_the_angle():
    q1, q2 = _quats(2, seed=8)
    assert g.rotation_angle(g.slerp(q1, q2, 0.0), q1) < 1e-6
    assert g.rotation_angle(g.slerp(q1, q2, 1.0), q2) < 1e-6
    half = g.slerp(q1, q2, 0.5)
    total = g.rotation_angle(q1, q2)
    assert math.isclose(g.rotation_angle(q1, half), total / 2, abs_tol=1e-9)
    # shortest arc: -q2 is the same rotation and gives the same path
    assert g.rotation_angle(g.slerp(q1, -q2, 0.5), half) < 1e-6


def test_rotation_angle_is_the_batched_angle_in_radians():
    a, b = _quats(20, seed=9), _quats(20, seed=10)
    batched = np.deg2rad(g.quaternion_angle(a, b))
    np.testing.assert_allclose([g.rotation_angle(x, y) for x, y in zip(a, b)], batched, atol=1e-9)
    np.testing.assert_allclose(batched, (Rotation.from_quat(a, scalar_first=True).inv() * Rotation.from_quat(b, scalar_first=True)).magnitude(), atol=1e-9)


def test_yaw_quat_round_trips_through_quat_yaw_and_top_down_points_down():
    for yaw in np.linspace(-np.pi + 1e-3, np.pi - 1e-3, 25):
        assert math.isclose(g.quat_yaw(g.yaw_quat(yaw)), yaw, abs_tol=1e-12)
        m = g.quat_to_matrix(g.top_down_quat(yaw))
        np.testing.assert_allclose(m[:, 2], [0.0, 0.0, -1.0], atol=1e-12)  # TCP z axis down
        closing_yaw = math.atan2(m[1, 1], m[0, 1])  # fingers close along the object's y axis, up to the symmetry
        assert math.isclose(abs(g.wrap_angle(2 * (closing_yaw - (yaw + np.pi / 2)))), 0.0, abs_tol=1e-9)
    assert -np.pi <= g.wrap_angle(3 * np.pi) < np.pi


def test_axes_quat_frame_has_the_requested_axes():
    approach, closing = np.array([0.0, 0.3, -1.0]), np.array([1.0, 0.0, 0.2])
    q = g.axes_quat(approach, closing)
    m = g.quat_to_matrix(q)
    z = approach / np.linalg.norm(approach)
    np.testing.assert_allclose(m[:, 2], z, atol=1e-12)
    assert m[:, 1] @ closing > 0 and abs(m[:, 1] @ z) < 1e-12
    assert q[0] >= 0
    with pytest.raises(ValueError, match="parallel"):
        g.axes_quat(approach, 2 * approach)


def test_to_numpy_of_tensor_and_sequence():
    t = torch.arange(6.0, requires_grad=True).reshape(2, 3)
    np.testing.assert_array_equal(g.to_numpy(t), np.arange(6.0).reshape(2, 3))
    assert isinstance(g.to_numpy([1, 2]), np.ndarray)
