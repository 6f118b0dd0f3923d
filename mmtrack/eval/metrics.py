"""The paper's error metrics, on plain arrays.

For n synchronised samples k of a ground-truth position ``p1_k`` and an
estimate ``p2_k`` (Section V of the paper)::

    p_rmse = sqrt( sum_k |p1_k - p2_k|^2 / n )

and for unit quaternions ``q1_k``, ``q2_k``::

    q_err  = (1/n) sum_k arccos(|q1_k . q2_k|)

which is *half* the geodesic angle between the rotations (``|q1.q2| =
cos(theta/2)``); the geodesic angle ``2 arccos(|q1.q2|)`` is reported beside it,
labelled. Per-axis errors are reported as the paper's tables do: the mean of
``estimate - truth`` on each axis plus-minus its standard deviation.

The relative pose error (RPE, Sturm et al. 2012, as evo computes it) compares motions instead of poses,
so a constant offset between the frames does not count: for pairs of samples ``i`` and ``j = i + delta``
and poses ``P`` (truth) and ``Q`` (estimate) as 4x4 transforms::

    E_ij = (P_i^-1 P_j)^-1 (Q_i^-1 Q_j)

its translation ``|t(E_ij)|`` and rotation angle ``angle(R(E_ij))`` per pair.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmtrack.geometry import so3_log, transforms_from_xyzw


def rotation_vector_error(R_estimate: np.ndarray, R_truth: np.ndarray) -> np.ndarray:
    """The rotation vector of ``R_estimate R_truth^T``: the error as a left perturbation."""
    return so3_log(np.asarray(R_estimate) @ np.asarray(R_truth).T)


def p_rmse(truth: np.ndarray, estimate: np.ndarray) -> float:
    """3-D position RMSE (the paper's p_rmse), in the units of the inputs."""
    diff = np.asarray(estimate, dtype=np.float64) - np.asarray(truth, dtype=np.float64)
    return float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))


def quaternion_angles(truth: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """(n,) ``arccos(|q1 . q2|)`` per sample (radians), quaternions normalised first."""
    q1 = np.asarray(truth, dtype=np.float64)
    q2 = np.asarray(estimate, dtype=np.float64)
    q1 = q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    q2 = q2 / np.linalg.norm(q2, axis=1, keepdims=True)
    return np.arccos(np.clip(np.abs(np.sum(q1 * q2, axis=1)), 0.0, 1.0))


def q_err(truth: np.ndarray, estimate: np.ndarray) -> float:
    """The paper's q_err: the mean of ``arccos(|q1 . q2|)`` (half the geodesic angle), radians."""
    return float(np.mean(quaternion_angles(truth, estimate)))


def geodesic_angle(truth: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """(n,) rotation angle between truth and estimate, ``2 arccos(|q1 . q2|)``, radians."""
    return 2.0 * quaternion_angles(truth, estimate)


def _transforms(positions: np.ndarray, quaternions: np.ndarray) -> np.ndarray:
    return transforms_from_xyzw(positions, quaternions)


def relative_pose_errors(truth_positions: np.ndarray, truth_quaternions: np.ndarray, positions: np.ndarray,
                         quaternions: np.ndarray, delta: int = 1,
                         all_pairs: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(translation, rotation angle) of ``E_ij`` per pair (see the module's docstring), metres and radians.

    Pairs as evo forms them: consecutive ones ``(0, delta), (delta, 2 delta), ...`` by default, every
    ``(i, i + delta)`` with ``all_pairs``. Quaternions are (qx, qy, qz, qw).
    """
    P = _transforms(truth_positions, truth_quaternions)
    Q = _transforms(positions, quaternions)
    first = np.arange(0, len(P) - delta, 1 if all_pairs else delta)
    truth_motion = np.linalg.inv(P[first]) @ P[first + delta]
    estimate_motion = np.linalg.inv(Q[first]) @ Q[first + delta]
    E = np.linalg.inv(truth_motion) @ estimate_motion
    translation = np.linalg.norm(E[:, :3, 3], axis=1)
    cos = np.clip((np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return translation, np.arccos(cos)


@dataclass(frozen=True)
class ErrorSummary:
    """The figures of one row of the paper's tables (positions in metres, angles in radians).

    Attributes:
        n: synchronised samples.
        p_rmse: position RMSE.
        axis_mean, axis_std: (3,) mean and standard deviation of ``estimate - truth`` per axis.
        q_err, q_err_std: the paper's quaternion error (mean of arccos|q1.q2|) and its spread.
        geodesic_mean: mean rotation angle between the two (``2 arccos``).
        detection_rate: estimates with a valid pose / frames, when given.
    """

    n: int
    p_rmse: float
    axis_mean: np.ndarray
    axis_std: np.ndarray
    q_err: float
    q_err_std: float
    geodesic_mean: float
    detection_rate: float = float("nan")


def summarize(truth_positions: np.ndarray, truth_quaternions: np.ndarray, positions: np.ndarray,
              quaternions: np.ndarray, detection_rate: float = float("nan")) -> ErrorSummary:
    if len(positions) == 0:
        nan3 = np.full(3, np.nan)
        return ErrorSummary(0, float("nan"), nan3, nan3, float("nan"), float("nan"), float("nan"), detection_rate)
    diff = np.asarray(positions) - np.asarray(truth_positions)
    angles = quaternion_angles(truth_quaternions, quaternions)
    return ErrorSummary(len(diff), p_rmse(truth_positions, positions), diff.mean(axis=0), diff.std(axis=0),
                        float(angles.mean()), float(angles.std()), float(2 * angles.mean()), detection_rate)


def pose_error(position: np.ndarray, rotation: np.ndarray, T_truth: np.ndarray) -> np.ndarray:
    """(6,) error of a pose against a 4x4 truth in the contract's order: position, then rotation vector."""
    return np.concatenate([np.asarray(position) - T_truth[:3, 3], rotation_vector_error(rotation, T_truth[:3, :3])])


def rmse_position_rotation(errors: np.ndarray) -> tuple[float, float]:
    """(position RMSE, rotation RMSE) of (N, 6) pose errors: metres and radians."""
    errors = np.asarray(errors).reshape(-1, 6)
    return (float(np.sqrt(np.mean(np.sum(errors[:, :3] ** 2, axis=1)))),
            float(np.sqrt(np.mean(np.sum(errors[:, 3:] ** 2, axis=1)))))


def nees(error: np.ndarray, covariance: np.ndarray) -> float:
    """Normalised estimation error squared: ``e^T C^-1 e`` (its mean is the dimension when C is honest)."""
    return float(error @ np.linalg.solve(covariance, error))
