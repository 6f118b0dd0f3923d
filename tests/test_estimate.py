"""The output record: its rotation, matrix and GTSAM-convention covariance, against sampling from the definitions."""

from __future__ import annotations

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from mmtrack.estimate import estimate_from_pose
from mmtrack.geometry import so3_exp

RNG = np.random.default_rng(11)


def _random_covariance() -> np.ndarray:
    A = RNG.normal(size=(6, 6)) * np.array([1e-3, 2e-3, 5e-3, 2e-3, 1e-3, 3e-3])[:, None]
    return A @ A.T + 1e-9 * np.eye(6)


def test_the_record_holds_the_pose_it_was_given() -> None:
    R, t = Rotation.random(random_state=12).as_matrix(), RNG.normal(size=3)
    e = estimate_from_pose("plate", 1.5, R, t, _random_covariance(), True, np.arange(4), "filtered")
    assert e.quaternion[3] >= 0 and np.isclose(np.linalg.norm(e.quaternion), 1.0)
    assert np.allclose(e.rotation, R) and np.allclose(e.matrix[:3, :3], R) and np.allclose(e.matrix[:3, 3], t)


def test_the_gtsam_covariance_is_the_contract_one_in_gtsam_tangent_space() -> None:
    """Perturb T_left_body as the contract defines (dt in the left frame, dtheta about the left axes, left
    perturbation), read each sample back in GTSAM's convention (xi = Logmap(T^-1 T'), rotation first, body
    frame): their covariance is covariance_gtsam(), to sampling error (a relative standard error of about
    sqrt(2 / N) per entry, 5 of them allowed) and second order in the perturbation (1e-3 here)."""
    R, t = Rotation.random(random_state=13).as_matrix(), RNG.normal(size=3)
    covariance = _random_covariance()
    e = estimate_from_pose("plate", 0.0, R, t, covariance, True, np.arange(4), "filtered")
    T = gtsam.Pose3(e.matrix)
    samples = RNG.multivariate_normal(np.zeros(6), covariance, size=20000)
    xi = np.array([gtsam.Pose3.Logmap(T.between(gtsam.Pose3(_perturbed(R, t, d)))) for d in samples])
    empirical = np.cov(xi.T)
    expected = e.covariance_gtsam()
    scale = np.sqrt(np.outer(np.diag(expected), np.diag(expected)))
    assert np.all(np.abs(empirical - expected) <= 5 * np.sqrt(2 / len(samples)) * scale + 1e-3 * scale)


def _perturbed(R: np.ndarray, t: np.ndarray, d: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = so3_exp(d[3:]) @ R, t + d[:3]
    return T
