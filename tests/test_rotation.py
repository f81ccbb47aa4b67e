"""Rotation bins: wxyz convention, sign invariance, round trip within one bin (5°)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dnact_rl.rotation import bins_to_quaternion, quaternion_to_bins, quaternion_to_euler
from dnact_rl.geometry import canonical_quaternion, matrix_to_quaternion, quaternion_angle, quaternion_to_matrix


def _random_quats(n: int, seed: int = 0) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_quat(scalar_first=True)  # wxyz


def test_rotation_bins_round_trip_within_5_degrees():
    q = _random_quats(20000)
    bins = quaternion_to_bins(q)
    assert bins.dtype == np.int64 and bins.shape == (20000, 3)
    assert bins.min() >= 0 and bins.max() < 72
    err = quaternion_angle(bins_to_quaternion(bins), q)
    assert err.max() < 5.0, f"max round-trip error {err.max():.2f} deg"


def test_rotation_bins_round_trip_near_gimbal_lock():
    # pitch close to +-90 deg: plain per-axis rounding exceeds 5 deg there, the refinement must not
    rng = np.random.default_rng(1)
    n = 5000
    e = np.stack([rng.uniform(-180, 180, n), rng.choice([-1, 1], n) * rng.uniform(80, 90, n), rng.uniform(-180, 180, n)], -1)
    q = Rotation.from_euler("xyz", e, degrees=True).as_quat(scalar_first=True)
    err = quaternion_angle(bins_to_quaternion(quaternion_to_bins(q)), q)
    assert err.max() < 5.0


def test_rotation_bins_are_exact_on_bin_centres():
    rng = np.random.default_rng(2)
    bins = np.stack([rng.integers(0, 72, 500), rng.integers(19, 54, 500), rng.integers(0, 72, 500)], -1)
    assert np.array_equal(quaternion_to_bins(bins_to_quaternion(bins)), bins)


def test_quaternion_sign_flip_gives_same_bins():
    q = _random_quats(2000, seed=3)
    assert np.array_equal(quaternion_to_bins(q), quaternion_to_bins(-q))


def test_decoded_quaternions_are_canonical_unit_wxyz():
    q = bins_to_quaternion(np.array([[0, 36, 0], [36, 36, 54], [10, 20, 30]]))
    assert q.dtype == np.float32
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)
    assert (q[:, 0] >= 0).all()


def test_wxyz_convention_known_rotations():
    # 90 deg about z: wxyz = (cos 45, 0, 0, sin 45) -> Euler (0, 0, 90) -> bins (36, 36, 54)
    c = math.cos(math.pi / 4)
    qz = np.array([c, 0.0, 0.0, c])
    assert np.allclose(quaternion_to_euler(qz), [0, 0, 90], atol=1e-9)
    assert quaternion_to_bins(qz).tolist() == [36, 36, 54]
    # 90 deg about x
    qx = np.array([c, c, 0.0, 0.0])
    assert quaternion_to_bins(qx).tolist() == [54, 36, 36]
    # the same numbers read as xyzw would be a different rotation: the order matters
    assert quaternion_to_bins(np.array([0.0, 0.0, c, c])).tolist() != [36, 36, 54]
    # gripper pointing down (180 deg about x, ManiSkill's top-down TCP): bins (0, 36, 36)
    assert quaternion_to_bins(np.array([0.0, 1.0, 0.0, 0.0])).tolist() == [0, 36, 36]
    # the identity
    assert quaternion_to_bins(np.array([1.0, 0.0, 0.0, 0.0])).tolist() == [36, 36, 36]


def test_matches_scipy_extrinsic_xyz_and_matrices():
    r = Rotation.random(1000, random_state=4)
    q = r.as_quat(scalar_first=True)
    assert np.allclose(quaternion_to_matrix(q), r.as_matrix(), atol=1e-12)
    assert np.allclose(quaternion_to_euler(q), r.as_euler("xyz", degrees=True), atol=1e-7)
    assert quaternion_angle(matrix_to_quaternion(r.as_matrix()), q).max() < 1e-4


def test_torch_input_any_batch_shape():
    q = torch.from_numpy(_random_quats(24, seed=5)).reshape(2, 3, 4, 4)
    b = quaternion_to_bins(q)
    assert isinstance(b, torch.Tensor) and b.shape == (2, 3, 4, 3) and b.dtype == torch.int64
    assert torch.equal(b.reshape(-1, 3), quaternion_to_bins(q.reshape(-1, 4)))
    assert bins_to_quaternion(b).shape == (2, 3, 4, 4)


def test_canonical_quaternion_hemisphere():
    q = np.array([[-0.5, 0.5, 0.5, 0.5], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, -2.0]])
    out = canonical_quaternion(q)
    assert np.allclose(out, [[0.5, -0.5, -0.5, -0.5], [0, 1, 0, 0], [0, 0, 0, 1]])


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match=r"expected quaternions of shape \(\.\.\., 4\), got \(3, 3\)"):
        quaternion_to_bins(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="zero quaternion"):
        quaternion_to_bins(np.zeros(4))
    with pytest.raises(ValueError, match="rotation bins must lie in"):
        bins_to_quaternion(np.array([0, 72, 0]))
    with pytest.raises(ValueError, match="integer rotation bins"):
        bins_to_quaternion(np.array([0.0, 1.0, 2.0]))
    with pytest.raises(ValueError, match="num_bins"):
        quaternion_to_bins(np.array([1.0, 0, 0, 0]), num_bins=7)


@pytest.mark.parametrize("beta_bin", [18, 54])
def test_gimbal_lock_bins_are_canonical_and_decode_unchanged(beta_bin):
    # at beta = -+90 deg a whole line of (alpha, gamma) pairs is one rotation: one label for it
    a, g = np.meshgrid(np.arange(72), np.arange(0, 72, 7), indexing="ij")
    bins = np.stack([a.ravel(), np.full(a.size, beta_bin), g.ravel()], -1)
    q = bins_to_quaternion(bins)
    out = quaternion_to_bins(q)
    assert (out[:, 0] == 36).all() and (out[:, 1] == beta_bin).all()
    assert quaternion_angle(bins_to_quaternion(out), q).max() < 0.1  # float32 decoding
    # the same rotation reached through different (alpha, gamma) gets the same bins
    inv = (bins[:, 0] + bins[:, 2]) % 72 if beta_bin == 18 else (bins[:, 2] - bins[:, 0]) % 72
    for s in np.unique(inv):
        assert len({tuple(r) for r in out[inv == s]}) == 1


def test_near_gimbal_lock_noise_gives_one_label():
    # PutInSafe's insertions: pitch -89.7 deg, alpha / gamma swing by 180 deg between demos
    e = np.array([[91.08, -89.72, 86.69], [-95.65, -89.71, -87.99], [-90.91, -89.73, -96.53]])
    q = Rotation.from_euler("xyz", e, degrees=True).as_quat(scalar_first=True)
    out = quaternion_to_bins(q)
    assert (out[:, :2] == [36, 18]).all()
    assert np.abs(((out[:, 2] - out[0, 2] + 36) % 72) - 36).max() <= 1  # within one bin of each other
    assert quaternion_angle(bins_to_quaternion(out), q).max() < 5.0


def test_canonical_bins_leave_regular_triples_and_other_bin_counts():
    from dnact_rl.rotation import canonical_bins

    t = torch.tensor([[10, 30, 20], [5, 40, 70]])
    assert torch.equal(canonical_bins(t), t)
    t = torch.tensor([[1, 2, 3]])
    assert torch.equal(canonical_bins(t, num_bins=10), t)
