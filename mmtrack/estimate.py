"""The tracker's output record: one body's pose, with its covariance, at one time."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mmtrack.geometry import quaternion_xyzw, rotations_from_xyzw, se3
from mmtrack.records import fast_init


@fast_init
@dataclass(frozen=True)
class PoseEstimate:
    """One body's pose at one time.

    Attributes:
        body: body name.
        t: seconds (the frame's mid-exposure time).
        position: (3,) metres, ``t`` of ``T_left_body`` (``p_left = R p_body + t``).
        quaternion: (4,) (qx, qy, qz, qw) of R, Hamilton, scalar last.
        covariance: (6, 6), order (x, y, z, rot_x, rot_y, rot_z): position in the
            left camera frame, rotation as a small rotation vector about the left
            camera frame's axes (left perturbation) — as ROS ``PoseWithCovariance``.
        valid: True for a measured estimate, False for a coasting prediction.
        markers: indices of the body's markers measured in this frame.
        kind: ``"frame"`` (per-frame fit), ``"filtered"``, ``"smoothed"`` or ``"predicted"``.
    """

    body: str
    t: float
    position: np.ndarray
    quaternion: np.ndarray
    covariance: np.ndarray
    valid: bool
    markers: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    kind: str = "frame"

    @property
    def rotation(self) -> np.ndarray:
        return rotations_from_xyzw(self.quaternion)

    @property
    def matrix(self) -> np.ndarray:
        """4x4 T_left_body."""
        return se3(self.rotation, self.position)

    def covariance_gtsam(self) -> np.ndarray:
        """The same uncertainty in GTSAM's Pose3 convention: order (rot, trans), body frame, right perturbation.

        With ``T' = T exp(xi)``: ``xi_rot = R^T dtheta`` and ``xi_trans = R^T dt``
        (to first order), so the covariance is ``A C A^T`` with that linear map.
        """
        R = self.rotation
        A = np.zeros((6, 6))
        A[:3, 3:] = R.T  # body rotation from left rotation
        A[3:, :3] = R.T  # body translation from left translation
        return A @ self.covariance @ A.T


def estimate_from_pose(body: str, t: float, R: np.ndarray, position: np.ndarray, covariance: np.ndarray,
                       valid: bool, markers: np.ndarray, kind: str) -> PoseEstimate:
    return PoseEstimate(body, float(t), np.asarray(position, dtype=np.float64).copy(), quaternion_xyzw(R),
                        np.asarray(covariance, dtype=np.float64), bool(valid), np.asarray(markers, dtype=int), kind)
