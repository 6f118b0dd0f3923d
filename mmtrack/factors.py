"""A body's observation → GTSAM measurement factors.

Per marker, on the measurements of its projected centre
(:meth:`mmtrack.observation.BodyObservation.centres`: image-centroid shift and
the right camera's learned row offset removed):

* seen by both cameras: a ``GenericStereoFactor3D`` with ``Cal3_S2Stereo`` on
  rectified coordinates ``(u_l, u_r, v)``; both cameras measure the row, so ``v``
  is their inverse-variance mean. The rectified camera sits at ``R1^T`` in the
  left frame;
* seen by one camera: a ``GenericProjectionFactorCal3_S2`` on its undistorted
  pixels (the right camera at its pose in the left frame).

Each with its detection's sigma and, optionally, a robust kernel (Huber,
Cauchy, Geman–McClure; width in sigmas), so that a wrong detection loses its
pull on the pose. The variables are GTSAM's: ``X`` the left camera in the body
frame, ``L(i)`` marker i in the body frame.
"""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np

from mmtrack.config import SmootherConfig
from mmtrack.geometry import se3, se3_inverse
from mmtrack.observation import BodyObservation
from mmtrack.pose import StereoObservations
from mmtrack.rig import StereoRig

_ESTIMATORS: dict[str, Any] = {"huber": gtsam.noiseModel.mEstimator.Huber, "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
               "geman_mcclure": gtsam.noiseModel.mEstimator.GemanMcClure}


class MeasurementFactors:
    """Configured once with the rig and the smoother's settings; ``add`` turns an observation into factors."""

    def __init__(self, rig: StereoRig, settings: SmootherConfig) -> None:
        self.rig = rig
        self.settings = settings
        rect = rig.rectification
        self.stereo_calibration = gtsam.Cal3_S2Stereo(rect.P1[0, 0], rect.P1[1, 1], 0.0, rect.P1[0, 2], rect.P1[1, 2],
                                                      rect.baseline)
        self.left_rectified = gtsam.Pose3(gtsam.Rot3(rect.R1.T), np.zeros(3))  # rectified camera in the left frame
        self.left_calibration = gtsam.Cal3_S2(rig.left.K[0, 0], rig.left.K[1, 1], 0.0, rig.left.K[0, 2],
                                              rig.left.K[1, 2])
        self.right_calibration = gtsam.Cal3_S2(rig.right.K[0, 0], rig.right.K[1, 1], 0.0, rig.right.K[0, 2],
                                               rig.right.K[1, 2])
        self.right_in_left = gtsam.Pose3(se3_inverse(se3(rig.R, rig.T)))
        kernel = settings.robust_kernel
        self.estimator = None if kernel == "none" else _ESTIMATORS[kernel].Create(settings.kernel_width)

    def _robust(self, base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        if self.estimator is None:
            return base
        return gtsam.noiseModel.Robust.Create(self.estimator, base)

    def add(self, graph: gtsam.NonlinearFactorGraph, observation: BodyObservation, pose_key: int,
            landmark_key, centres: StereoObservations | None = None) -> None:
        """Add the factors of one frame's observation on ``pose_key`` and ``landmark_key(marker)``.

        ``centres``: ``observation.centres(rig)``, when the caller has them already.
        """
        rig = self.rig
        centres = observation.centres(rig) if centres is None else centres
        seen_left, seen_right = observation.seen_left, observation.seen_right
        stereo = seen_left & seen_right
        rect_left = np.full_like(centres.uv_left, np.nan)
        rect_right = np.full_like(centres.uv_right, np.nan)
        if stereo.any():
            rect_left[stereo] = rig.rectify_points(centres.uv_left[stereo], "left")
            rect_right[stereo] = rig.rectify_points(centres.uv_right[stereo], "right")
        mono_left, mono_right = seen_left & ~stereo, seen_right & ~stereo
        undistorted_left = np.full_like(centres.uv_left, np.nan)
        undistorted_right = np.full_like(centres.uv_right, np.nan)
        if mono_left.any():
            undistorted_left[mono_left] = rig.left.undistort(centres.uv_left[mono_left])
        if mono_right.any():
            undistorted_right[mono_right] = rig.right.undistort(centres.uv_right[mono_right])
        # plain Python numbers for the loop: indexing numpy arrays element by element costs more than the factors
        sigma_left, sigma_right = centres.sigma_left.tolist(), centres.sigma_right.tolist()
        rect_l, rect_r = rect_left.tolist(), rect_right.tolist()
        kinds = (stereo * 1 + mono_left * 2 + mono_right * 3).tolist()
        for j, marker in enumerate(observation.marker_index.tolist()):
            landmark = landmark_key(marker)
            if kinds[j] == 1:
                w_l, w_r = 1.0 / sigma_left[j] ** 2, 1.0 / sigma_right[j] ** 2
                row = (w_l * rect_l[j][1] + w_r * rect_r[j][1]) / (w_l + w_r)
                noise = self._robust(gtsam.noiseModel.Diagonal.Sigmas(
                    np.array([sigma_left[j], sigma_right[j], (w_l + w_r) ** -0.5])))
                graph.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(rect_l[j][0], rect_r[j][0], row), noise,
                                                      pose_key, landmark, self.stereo_calibration, self.left_rectified))
            elif kinds[j] == 2:
                noise = self._robust(gtsam.noiseModel.Isotropic.Sigma(2, sigma_left[j]))
                graph.add(gtsam.GenericProjectionFactorCal3_S2(undistorted_left[j], noise, pose_key, landmark,
                                                               self.left_calibration))
            elif kinds[j] == 3:
                noise = self._robust(gtsam.noiseModel.Isotropic.Sigma(2, sigma_right[j]))
                graph.add(gtsam.GenericProjectionFactorCal3_S2(undistorted_right[j], noise, pose_key, landmark,
                                                               self.right_calibration, self.right_in_left))
