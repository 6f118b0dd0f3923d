"""The shared geometry against scipy's rotations and the definitions, on random rotations and stacks of them."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mmtrack.geometry import (
    quaternion_xyzw,
    quaternions_xyzw,
    rotation_angle,
    rotation_angles,
    rotations_from_xyzw,
    se3,
    se3_inverse,
    skew,
    so3_exp,
    so3_log,
    transforms_from_xyzw,
)

RNG = np.random.default_rng(3)


def test_skew_is_the_cross_product_for_one_vector_and_a_stack() -> None:
    a, b = RNG.normal(size=(5, 3)), RNG.normal(size=(5, 3))
    assert np.allclose(np.einsum("nij,nj->ni", skew(a), b), np.cross(a, b))
    assert np.allclose(skew(a[0]) @ b[0], np.cross(a[0], b[0]))


def test_a_transform_and_its_inverse_compose_to_the_identity() -> None:
    R, t = Rotation.random(6, random_state=4).as_matrix(), RNG.normal(size=(6, 3))
    T = se3(R, t)
    assert T.shape == (6, 4, 4) and np.allclose(T[:, 3], [0, 0, 0, 1])
    assert np.allclose(T @ se3_inverse(T), np.eye(4))
    assert np.allclose(se3_inverse(T[2]), np.linalg.inv(T[2]))


def test_exp_and_log_agree_with_scipy() -> None:
    vectors = RNG.normal(size=(7, 3))
    vectors *= (RNG.uniform(0.0, np.pi, 7) / np.linalg.norm(vectors, axis=1))[:, None]
    assert np.allclose(so3_exp(vectors), Rotation.from_rotvec(vectors).as_matrix())
    assert np.allclose(so3_exp(vectors[0]), Rotation.from_rotvec(vectors[0]).as_matrix())
    assert np.allclose(so3_log(so3_exp(vectors)), vectors)
    assert np.allclose(so3_log(so3_exp(vectors[1])), vectors[1])


def test_the_angle_between_two_rotations() -> None:
    R = Rotation.random(random_state=5).as_matrix()
    turn = so3_exp(np.array([0.0, 0.3, 0.0]))
    assert np.isclose(rotation_angle(turn @ R, R), 0.3)
    assert isinstance(rotation_angle(R, R), float)
    assert np.allclose(rotation_angles(np.stack([turn @ R, R]), np.stack([R, R])), [0.3, 0.0])


def test_quaternions_round_trip_with_the_scalar_last_and_w_non_negative() -> None:
    R = Rotation.random(8, random_state=6).as_matrix()
    for single in R:
        q = quaternion_xyzw(single)
        assert q[3] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
        assert np.allclose(rotations_from_xyzw(q), single)
    assert np.allclose(rotations_from_xyzw(quaternions_xyzw(R)), R)
    positions = RNG.normal(size=(8, 3))
    assert np.allclose(transforms_from_xyzw(positions, quaternions_xyzw(R)), se3(R, positions))


def test_the_compiled_quaternion_is_gtsams_bit_for_bit_at_every_angle() -> None:
    """The estimates' quaternion is GTSAM's ``Rot3.toQuaternion`` (Eigen's conversion), written out: the same bits,
    on rotations of every size, down to 1e-4 rad and up to within 1e-3 rad of a half turn, where the conversion
    changes branch (the trace's sign)."""
    import gtsam

    rng = np.random.default_rng(17)
    for n in range(4000):
        axis = rng.normal(size=3)
        angle = (rng.uniform(0.0, np.pi), rng.uniform(0.0, 1e-4), np.pi - rng.uniform(0.0, 1e-3),
                 rng.uniform(2.0, np.pi))[n % 4]
        rotation = gtsam.Rot3.Expmap(axis / np.linalg.norm(axis) * angle)
        reference = rotation.toQuaternion()
        expected = np.array([reference.x(), reference.y(), reference.z(), reference.w()])
        expected = -expected if expected[3] < 0 else expected
        np.testing.assert_array_equal(quaternion_xyzw(rotation.matrix()), expected)


def test_rotation_angle_is_opencvs_rodrigues_angle() -> None:
    """From 1e-8 rad to pi: the norm of cv2.Rodrigues' vector to 1e-9 rad, and 0 where OpenCV rounds to 0."""
    import cv2

    rng = np.random.default_rng(6)
    for _ in range(3000):
        R_b = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        axis = rng.normal(size=3)
        angle = 10.0 ** rng.uniform(-8, np.log10(np.pi))
        R_a = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix() @ R_b
        expected = float(np.linalg.norm(cv2.Rodrigues(R_a @ R_b.T)[0]))
        found = rotation_angle(R_a, R_b)
        assert abs(found - expected) <= 1e-9
        assert (found == 0.0) == (expected == 0.0)
        if angle > 1e-4:
            assert abs(found - angle) <= 1e-9
