"""A body's observation → GTSAM measurement factors.

Per marker, on the measurements of its projected centre
(:meth:`mmtrack.observation.BodyObservation.centres`: image-centroid shift and
the right camera's learned row offset removed).

Markers held fixed (:meth:`MeasurementFactors.add_fixed`, the tracker's
default): one ``KnownLandmarkFactorPose3`` per marker on ``X`` alone, the
projection factors of the cameras that saw it linearised in the marker's
camera-frame point (:func:`fixed_marker_information`), and the pose covariance
the markers' own uncertainty adds (:func:`consider_covariance`).

Markers as variables ``L(i)`` (:meth:`MeasurementFactors.add`: body
calibration's adjustment, and ``smoother.markers: estimated``):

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
import numba
import numpy as np

from mmtrack import camera_kernels
from mmtrack.config import SmootherConfig
from mmtrack.geometry import se3, se3_inverse
from mmtrack.observation import BodyObservation
from mmtrack.pose import StereoObservations
from mmtrack.rig import StereoRig
from mmtrack.small_linalg import sandwich, spd_inverse, spd_solve

_ESTIMATORS: dict[str, Any] = {"huber": gtsam.noiseModel.mEstimator.Huber, "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
               "geman_mcclure": gtsam.noiseModel.mEstimator.GemanMcClure}


@numba.njit(cache=True, nogil=True)
def fixed_marker_information(model: np.ndarray, R0: np.ndarray, t0: np.ndarray, rays_left: np.ndarray,
                             sigma_left: np.ndarray, rays_right: np.ndarray, sigma_right: np.ndarray,
                             R: np.ndarray, T: np.ndarray, focals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per marker, the information (3, 3) and anchor (3,) of :meth:`MeasurementFactors.add_fixed`.

    ``rays_*``: (K, 2) normalised image coordinates, NaN where that camera did not see the marker;
    ``focals``: fx, fy of the left camera, then of the right. Compiled: a handful of 3x3 products per
    marker, where numpy's per-call cost would be the whole of it.
    """
    count = model.shape[0]
    information = np.zeros((count, 3, 3))
    anchored = np.zeros((count, 3))
    # written out element by element: numba's small matrix products each allocate and call BLAS
    near = np.empty(3)
    point = np.empty(3)
    rows = np.empty((2, 3))  # the pinhole Jacobian, with respect to the left-frame point
    anchor = np.empty(3)
    for n in range(count):
        for r in range(3):  # the marker at the start, left frame
            near[r] = R0[r, 0] * model[n, 0] + R0[r, 1] * model[n, 1] + R0[r, 2] * model[n, 2] + t0[r]
        weighted = near.copy()  # the 1 m prior's share (information I, anchored at the start's point)
        info = np.eye(3)
        for side in range(2):
            ray = rays_left[n] if side == 0 else rays_right[n]
            if np.isnan(ray[0]):
                continue
            sigma = sigma_left[n] if side == 0 else sigma_right[n]
            fx, fy = focals[2 * side], focals[2 * side + 1]
            for r in range(3):  # in this camera's frame
                point[r] = near[r] if side == 0 else R[r, 0] * near[0] + R[r, 1] * near[1] + R[r, 2] * near[2] + T[r]
            dx, dy = ray[0], ray[1]
            depth = max((point[0] * dx + point[1] * dy + point[2]) / (dx * dx + dy * dy + 1.0), 1e-6)
            j0 = (fx / depth, 0.0, -fx * dx / depth)
            j1 = (0.0, fy / depth, -fy * dy / depth)
            ray_point = (dx * depth, dy * depth, depth)
            for c in range(3):
                if side == 0:
                    rows[0, c], rows[1, c], anchor[c] = j0[c], j1[c], ray_point[c]
                else:  # J R, and the ray's point back in the left frame, R^T (a - T)
                    rows[0, c] = j0[0] * R[0, c] + j0[1] * R[1, c] + j0[2] * R[2, c]
                    rows[1, c] = j1[0] * R[0, c] + j1[1] * R[1, c] + j1[2] * R[2, c]
                    anchor[c] = (R[0, c] * (ray_point[0] - T[0]) + R[1, c] * (ray_point[1] - T[1])
                                 + R[2, c] * (ray_point[2] - T[2]))
            inverse_variance = 1.0 / (sigma * sigma)
            along0 = (rows[0, 0] * anchor[0] + rows[0, 1] * anchor[1] + rows[0, 2] * anchor[2]) * inverse_variance
            along1 = (rows[1, 0] * anchor[0] + rows[1, 1] * anchor[1] + rows[1, 2] * anchor[2]) * inverse_variance
            for a in range(3):
                for b in range(3):
                    info[a, b] += (rows[0, a] * rows[0, b] + rows[1, a] * rows[1, b]) * inverse_variance
                weighted[a] += rows[0, a] * along0 + rows[1, a] * along1
        information[n] = info
        anchored[n] = spd_solve(info, weighted)
    return information, anchored


@numba.njit(cache=True, inline="always")
def _times_3x6(A: np.ndarray, X: np.ndarray, out: np.ndarray) -> None:
    """``out = A X`` for a 3x3 A and a 3x6 X, written out: numba's product would allocate and call BLAS."""
    for r in range(3):
        for c in range(6):
            out[r, c] = A[r, 0] * X[0, c] + A[r, 1] * X[1, c] + A[r, 2] * X[2, c]


@numba.njit(cache=True, inline="always")
def _add_transpose_times(X: np.ndarray, Y: np.ndarray, out: np.ndarray) -> None:
    """``out += X^T Y`` for 3x6 X and Y."""
    for a in range(6):
        for b in range(6):
            out[a, b] += X[0, a] * Y[0, b] + X[1, a] * Y[1, b] + X[2, a] * Y[2, b]


@numba.njit(cache=True, nogil=True)
def consider_covariance(model: np.ndarray, R0: np.ndarray, t0: np.ndarray, information: np.ndarray,
                        marker_sigma: np.ndarray) -> np.ndarray:
    """The pose covariance the markers' own uncertainty adds, markers held fixed (a "consider" covariance).

    A marker off by ``dm`` (body frame) moves its point by ``R dm``; through one frame's least squares
    ``H dxi = sum J_i^T W_i R dm_i`` that moves the pose, so
    ``C = H^-1 (sum J_i^T W_i R S_i R^T W_i J_i) H^-1`` with ``S_i = diag(marker_sigma_i^2)``,
    ``J_i = [I, -[R m_i]x]`` (the contract's perturbation: position added, rotation about the body's origin
    in the camera's axes, position first) and ``W_i`` the marker's
    information. The error is the same in every frame of the window, so the window's averaging does not
    shrink it: it is added to each estimate's covariance instead of to each frame's noise.
    """
    H = np.zeros((6, 6))
    B = np.zeros((6, 6))
    J = np.zeros((3, 6))
    J[0, 0] = J[1, 1] = J[2, 2] = 1.0
    WJ = np.empty((3, 6))
    spread = np.empty((3, 3))  # R S R^T, the marker's error in camera axes
    SWJ = np.empty((3, 6))
    for n in range(model.shape[0]):
        p0 = R0[0, 0] * model[n, 0] + R0[0, 1] * model[n, 1] + R0[0, 2] * model[n, 2]
        p1 = R0[1, 0] * model[n, 0] + R0[1, 1] * model[n, 1] + R0[1, 2] * model[n, 2]
        p2 = R0[2, 0] * model[n, 0] + R0[2, 1] * model[n, 1] + R0[2, 2] * model[n, 2]
        # the lever arm from the body's origin, left-camera axes: J = [I, -[p]x]
        J[0, 4], J[0, 5] = p2, -p1
        J[1, 3], J[1, 5] = -p2, p0
        J[2, 3], J[2, 4] = p1, -p0
        _times_3x6(information[n], J, WJ)
        _add_transpose_times(J, WJ, H)
        s0, s1, s2 = marker_sigma[n, 0] ** 2, marker_sigma[n, 1] ** 2, marker_sigma[n, 2] ** 2
        for a in range(3):
            for b in range(3):
                spread[a, b] = R0[a, 0] * s0 * R0[b, 0] + R0[a, 1] * s1 * R0[b, 1] + R0[a, 2] * s2 * R0[b, 2]
        _times_3x6(spread, WJ, SWJ)
        _add_transpose_times(WJ, SWJ, B)
    return sandwich(spd_inverse(H), B)  # H^-1 is symmetric


@numba.njit(cache=True, nogil=True)
def fixed_marker_terms(K_left, D_left, K_right, D_right, R_rig, T_rig, model, R0, t0, uv_left, sigma_left,
                       uv_right, sigma_right, marker_sigma):
    """:func:`fixed_marker_information` and :func:`consider_covariance` from the detections' pixels (NaN where
    a camera missed a marker), their rays undistorted here: one compiled call a frame, where the five it
    replaces cost more in overhead than in arithmetic."""
    count = model.shape[0]
    rays = (np.full((count, 2), np.nan), np.full((count, 2), np.nan))
    for side in range(2):
        uv = uv_left if side == 0 else uv_right
        seen = np.flatnonzero(np.isfinite(uv[:, 0]))
        if len(seen) == 0:
            continue
        K, D = (K_left, D_left) if side == 0 else (K_right, D_right)
        undistorted = camera_kernels.normalize(K, D, uv[seen])
        for row in range(len(seen)):
            rays[side][seen[row]] = undistorted[row]
    focals = np.array([K_left[0, 0], K_left[1, 1], K_right[0, 0], K_right[1, 1]])
    information, anchored = fixed_marker_information(model, R0, t0, rays[0], sigma_left, rays[1], sigma_right, R_rig,
                                                     T_rig, focals)
    return information, anchored, consider_covariance(model, R0, t0, information, marker_sigma)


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
        # a detection's sigma is in raw pixels; rectification zooms by about P/K, and the stereo factor's
        # coordinates are rectified pixels
        self._rectified_scale = np.array([rect.P1[0, 0] / rig.left.K[0, 0], rect.P1[1, 1] / rig.left.K[1, 1],
                                          rect.P2[0, 0] / rig.right.K[0, 0], rect.P2[1, 1] / rig.right.K[1, 1]])
        self._right_rotation = np.ascontiguousarray(rig.R, dtype=np.float64)
        self._right_offset = np.ascontiguousarray(np.asarray(rig.T, dtype=np.float64).reshape(3))
        self._focals = np.array([rig.left.K[0, 0], rig.left.K[1, 1], rig.right.K[0, 0], rig.right.K[1, 1]])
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
        column_scale_left, row_scale_left, column_scale_right, row_scale_right = self._rectified_scale.tolist()
        for j, marker in enumerate(observation.marker_index.tolist()):
            landmark = landmark_key(marker)
            if kinds[j] == 1:
                w_l, w_r = 1.0 / (sigma_left[j] * row_scale_left) ** 2, 1.0 / (sigma_right[j] * row_scale_right) ** 2
                row = (w_l * rect_l[j][1] + w_r * rect_r[j][1]) / (w_l + w_r)
                noise = self._robust(gtsam.noiseModel.Diagonal.Sigmas(
                    np.array([sigma_left[j] * column_scale_left, sigma_right[j] * column_scale_right,
                              (w_l + w_r) ** -0.5])))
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

    def add_fixed(self, graph: gtsam.NonlinearFactorGraph, observation: BodyObservation, pose_key: int,
                  T_left_body: np.ndarray, marker_sigma: np.ndarray,
                  centres: StereoObservations | None = None) -> np.ndarray:
        """The frame's factors on ``pose_key`` alone, each marker held at its body-frame position.

        Per marker, one ``KnownLandmarkFactorPose3`` on ``p = X^-1 m`` (the marker in the left camera's
        frame): the projection factors of the cameras that saw it, linearised in ``p`` at the point of each
        camera's ray nearest the marker at ``T_left_body`` (the frame's start). A camera c contributes the
        information ``A_c^T J_c^T J_c A_c / sigma_c^2`` with J_c the pinhole's Jacobian at that point and A_c
        the left-to-c rotation; summed, they are anchored at ``pbar = Lambda^-1 sum Lambda_c a_c``, the
        linearised triangulation. One camera leaves the ray's direction free, held only by a 1 m prior at
        the start's depth. The error of the linearisation is second order in the distance from the anchor
        to the fitted point (noise: ~1e-4 of the depth), so this is the projection factor to ~1e-8; what it
        buys is a graph without landmark variables, whose updates cost the same whatever the window's length
        (with the markers as variables, each update touches every frame of the window).
        ``marker_sigma``: (K, 3) body-frame sigmas of the observed markers. Returns the covariance their
        uncertainty adds to the pose (:func:`consider_covariance`), at ``T_left_body``.
        """
        rig = self.rig
        centres = observation.centres(rig) if centres is None else centres
        model = np.ascontiguousarray(centres.model, dtype=np.float64)
        R0, t0 = np.ascontiguousarray(T_left_body[:3, :3]), np.ascontiguousarray(T_left_body[:3, 3])
        sigma_left = np.asarray(centres.sigma_left, dtype=np.float64)
        sigma_right = np.asarray(centres.sigma_right, dtype=np.float64)
        marker_sigma = np.ascontiguousarray(marker_sigma, dtype=np.float64)
        kernel_rig = rig.kernel_stereo
        if kernel_rig is not None:
            information, anchored, consider = fixed_marker_terms(
                *kernel_rig[:6], model, R0, t0, np.ascontiguousarray(centres.uv_left, dtype=np.float64), sigma_left,
                np.ascontiguousarray(centres.uv_right, dtype=np.float64), sigma_right, marker_sigma)
        else:
            seen_left, seen_right = observation.seen_left, observation.seen_right
            rays_left = np.full((len(model), 2), np.nan)
            rays_right = np.full((len(model), 2), np.nan)
            if seen_left.any():
                rays_left[seen_left] = rig.left.normalize(centres.uv_left[seen_left])
            if seen_right.any():
                rays_right[seen_right] = rig.right.normalize(centres.uv_right[seen_right])
            information, anchored = fixed_marker_information(model, R0, t0, rays_left, sigma_left, rays_right,
                                                             sigma_right, self._right_rotation, self._right_offset,
                                                             self._focals)
            consider = consider_covariance(model, R0, t0, information, marker_sigma)
        for j in np.flatnonzero(observation.seen_left | observation.seen_right).tolist():
            noise = self._robust(gtsam.noiseModel.Gaussian.Information(information[j]))
            graph.add(gtsam.KnownLandmarkFactorPose3(pose_key, model[j], anchored[j], noise))
        return consider
