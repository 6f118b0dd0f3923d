"""The sliding-window factor graph: marker measurements in, smoothed poses with covariances out.

One graph per body, solved by GTSAM's ``IncrementalFixedLagSmoother`` (iSAM2
with variables older than the lag marginalised out). Variables, per frame k:

* ``X(k)``: ``Pose3`` of the **left camera in the body frame**, ``T_body_left``
  (the inverse of the output ``T_left_body``). This is GTSAM's own setting —
  a moving camera observing landmarks — with the body's frame as the world.
* ``V(k)``: its velocity, the ``Pose3`` tangent (angular, linear) in X's frame.
* ``L(i)``: the body-frame position of marker i, held by a tight prior
  (``landmark_sigma``): the body model is known, but not perfectly.

Factors:

* a **stereo projection factor** (``GenericStereoFactor3D`` with
  ``Cal3_S2Stereo``) per marker both cameras see, on rectified coordinates
  ``(u_l, u_r, v)``; the rectified camera sits at ``R1^T`` in the left frame;
* a **monocular projection factor** (``GenericProjectionFactorCal3_S2``, on
  undistorted pixels) per marker only one camera sees;
* a **constant-velocity prior** (``WnoaMotionFactorPose3``, white noise on
  acceleration with power spectral densities ``q``) between consecutive frames,
  so timestamps may be irregular;
* every measurement with a **robust kernel** (Huber or Cauchy, width in sigmas),
  so a wrong marker (a glint, a pair shifted along the epipolar line) loses its
  pull on the pose.

Track management: a body that is not seen **coasts** (predicted at constant
velocity, ``valid = False``) for ``coast_time``, then is dropped. A frame's
detections that fail a chi-square gate against the prediction are either a
**jump** (the per-frame fit is self-consistent: the body really is
elsewhere — the track restarts from it at once, so nothing is smoothed across
the jump) or an **outlier** set (rejected; the track restarts if that persists).

Covariances: GTSAM's marginal of ``X(k)`` is in X's tangent space (rotation
first, camera frame, right perturbation). With ``T = X^-1`` and
``X exp(xi) = (exp(-xi) T)^-1``, the contract's left perturbation of T is
``dtheta = -omega``, ``dt = [t]x omega - v`` (t = T's translation); that linear
map converts the covariance.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, V, X
from scipy.stats import chi2

from mmtrack.bodies import BodyModel
from mmtrack.config import TrackerConfig
from mmtrack.estimate import PoseEstimate, estimate_from_pose
from mmtrack.pipeline import BodyObservation, FrameMeasurement
from mmtrack.pose import PoseFit, StereoObservations, fit_pose, residuals_and_jacobian
from mmtrack.rig import StereoRig

#: prior on the first velocity of a track: the body may already be moving
_FIRST_VELOCITY_SIGMA = np.array([2.0, 2.0, 2.0, 3.0, 3.0, 3.0])  # rad/s, m/s
#: a per-frame fit whose chi2/dof is below this is self-consistent (a jump, not an outlier set)
_CONSISTENT_FIT = 4.0
#: iSAM2 relinearises a variable whose update moved it further than this (tangent units)
_RELINEARIZE = 1e-4
#: whitened residual at the prediction below which one iSAM2 step is converged
_ONE_STEP_RESIDUAL = 3.0
#: frames between refreshes of the velocity's marginal covariance
_VELOCITY_COVARIANCE_EVERY = 5


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def gtsam_to_contract(T_body_left: gtsam.Pose3, covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """X = T_body_left with its GTSAM marginal → (R, t, covariance) of T_left_body in the contract's convention."""
    T = T_body_left.inverse()
    t = T.translation()
    M = np.zeros((6, 6))  # (dt, dtheta) = M (omega, v)
    M[:3, :3] = _skew(t)
    M[:3, 3:] = -np.eye(3)
    M[3:, :3] = -np.eye(3)
    return T.rotation().matrix(), t, M @ covariance @ M.T


def contract_to_gtsam(T_left_body: np.ndarray, covariance: np.ndarray) -> tuple[gtsam.Pose3, np.ndarray]:
    """The inverse of :func:`gtsam_to_contract`."""
    t = T_left_body[:3, 3]
    M = np.zeros((6, 6))
    M[:3, :3] = _skew(t)
    M[:3, 3:] = -np.eye(3)
    M[3:, :3] = -np.eye(3)
    M_inv = np.linalg.inv(M)
    return gtsam.Pose3(T_left_body).inverse(), M_inv @ covariance @ M_inv.T


@dataclass
class _Track:
    """One body's graph and bookkeeping."""

    smoother: gtsam.IncrementalFixedLagSmoother
    k: int = 0
    t: float = 0.0  # time of X(k)
    t_seen: float = 0.0
    pose: gtsam.Pose3 = field(default_factory=gtsam.Pose3)
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(6))
    covariance: np.ndarray = field(default_factory=lambda: np.eye(6))  # of X(k), GTSAM convention
    velocity_covariance: np.ndarray = field(default_factory=lambda: np.eye(6))
    rejections: int = 0
    window: deque = field(default_factory=deque)  # (k, t, markers) of frames inside the lag


class BodySmoothers:
    """The factor graphs of all bodies; ``update`` takes one frame's measurements."""

    def __init__(self, rig: StereoRig, bodies: Sequence[BodyModel], config: TrackerConfig) -> None:
        self.rig = rig
        self.bodies = {b.name: b for b in bodies}
        self.config = config
        settings = config.smoother
        rect = rig.rectification
        self.stereo_calibration = gtsam.Cal3_S2Stereo(rect.P1[0, 0], rect.P1[1, 1], 0.0, rect.P1[0, 2], rect.P1[1, 2],
                                                      rect.baseline)
        self.left_rectified = gtsam.Pose3(gtsam.Rot3(rect.R1.T), np.zeros(3))  # rectified camera in the left frame
        self.left_calibration = gtsam.Cal3_S2(rig.left.K[0, 0], rig.left.K[1, 1], 0.0, rig.left.K[0, 2],
                                              rig.left.K[1, 2])
        self.right_calibration = gtsam.Cal3_S2(rig.right.K[0, 0], rig.right.K[1, 1], 0.0, rig.right.K[0, 2],
                                               rig.right.K[1, 2])
        T_right_left = np.eye(4)
        T_right_left[:3, :3], T_right_left[:3, 3] = rig.R, rig.T
        self.left_right = gtsam.Pose3(T_right_left).inverse()  # right camera in the left frame
        self.q = np.array([settings.angular_acceleration_noise**2] * 3 + [settings.acceleration_noise**2] * 3)
        self.landmark_noise = gtsam.noiseModel.Isotropic.Sigma(3, settings.landmark_sigma)
        self.first_velocity_noise = gtsam.noiseModel.Diagonal.Sigmas(_FIRST_VELOCITY_SIGMA)
        self.tracks: dict[str, _Track] = {}
        self.last_frame_t: float | None = None
        self._gate_levels: dict[int, float] = {}

    # -- noise models ---------------------------------------------------------
    def _robust(self, base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        settings = self.config.smoother
        if settings.robust_kernel == "none":
            return base
        estimators = {"huber": gtsam.noiseModel.mEstimator.Huber, "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
                      "geman_mcclure": gtsam.noiseModel.mEstimator.GemanMcClure}
        kernel = estimators[settings.robust_kernel].Create(settings.kernel_width)
        return gtsam.noiseModel.Robust.Create(kernel, base)

    def _pixel_sigma(self, sigma: float | np.ndarray) -> float | np.ndarray:
        settings = self.config.smoother
        return np.hypot(np.asarray(sigma) * settings.pixel_sigma_scale, settings.pixel_sigma_floor)

    def _measurement_factors(self, observation: BodyObservation, k: int, graph: gtsam.NonlinearFactorGraph) -> None:
        obs = observation.observations
        seen_left = np.isfinite(obs.uv_left[:, 0])
        seen_right = np.isfinite(obs.uv_right[:, 0])
        rect_left = np.full_like(obs.uv_left, np.nan)
        rect_right = np.full_like(obs.uv_right, np.nan)
        if seen_left.any():
            rect_left[seen_left] = self.rig.rectify_points(obs.uv_left[seen_left], "left")
        if seen_right.any():
            rect_right[seen_right] = self.rig.rectify_points(obs.uv_right[seen_right], "right")
        for j, marker in enumerate(observation.marker_index):
            landmark = L(int(marker))
            if seen_left[j] and seen_right[j]:
                s_l, s_r = float(self._pixel_sigma(obs.sigma_left[j])), float(self._pixel_sigma(obs.sigma_right[j]))
                # Both cameras measure the row: combine them (inverse-variance weights), the right one
                # corrected by the residual rectification offset the matcher learned for this pair.
                row_right = rect_right[j, 1] + (observation.row_offset[j] if j < observation.stereo_count else 0.0)
                w_l, w_r = 1.0 / s_l**2, 1.0 / s_r**2
                row = (w_l * rect_left[j, 1] + w_r * row_right) / (w_l + w_r)
                s_v = 1.0 / np.sqrt(w_l + w_r)
                noise = self._robust(gtsam.noiseModel.Diagonal.Sigmas(np.array([s_l, s_r, s_v])))
                measured = gtsam.StereoPoint2(rect_left[j, 0], rect_right[j, 0], row)
                graph.add(gtsam.GenericStereoFactor3D(measured, noise, X(k), landmark, self.stereo_calibration,
                                                      self.left_rectified))
            elif seen_left[j]:
                noise = self._robust(gtsam.noiseModel.Isotropic.Sigma(2, float(self._pixel_sigma(obs.sigma_left[j]))))
                uv = self.rig.left.undistort(obs.uv_left[j : j + 1])[0]
                graph.add(gtsam.GenericProjectionFactorCal3_S2(uv, noise, X(k), landmark, self.left_calibration))
            elif seen_right[j]:
                noise = self._robust(gtsam.noiseModel.Isotropic.Sigma(2, float(self._pixel_sigma(obs.sigma_right[j]))))
                uv = self.rig.right.undistort(obs.uv_right[j : j + 1])[0]
                graph.add(gtsam.GenericProjectionFactorCal3_S2(uv, noise, X(k), landmark, self.right_calibration,
                                                               self.left_right))

    # -- track life -------------------------------------------------------------
    def _fit(self, observation: BodyObservation) -> PoseFit:
        if observation.fit is not None:
            return observation.fit
        return fit_pose(self.rig, observation.observations, observation.initial_rotation,
                        observation.initial_translation)

    def _start(self, body: BodyModel, observation: BodyObservation, t: float) -> _Track:
        settings = self.config.smoother
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(_RELINEARIZE)
        params.relinearizeSkip = 1
        track = _Track(gtsam.IncrementalFixedLagSmoother(settings.lag, params), k=0, t=t, t_seen=t)
        graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
        fit = self._fit(observation)
        T_left_body = np.eye(4)
        T_left_body[:3, :3], T_left_body[:3, 3] = fit.R, fit.t
        pose, _ = contract_to_gtsam(T_left_body, fit.covariance)
        values.insert(X(0), pose)
        values.insert(V(0), np.zeros(6))
        graph.add(gtsam.PriorFactorVector(V(0), np.zeros(6), self.first_velocity_noise))
        for i, marker in enumerate(body.markers):
            values.insert(L(i), gtsam.Point3(marker))
            graph.add(gtsam.PriorFactorPoint3(L(i), gtsam.Point3(marker), self.landmark_noise))
            stamps[L(i)] = t
        self._measurement_factors(observation, 0, graph)
        stamps[X(0)] = t
        stamps[V(0)] = t
        track.smoother.update(graph, values, stamps)
        track.window.append((0, t, observation.marker_index))
        self._read_back(track)
        self.tracks[body.name] = track
        return track

    def _read_back(self, track: _Track) -> None:
        track.pose = track.smoother.calculateEstimatePose3(X(track.k))
        track.velocity = track.smoother.calculateEstimateVector(V(track.k))
        track.covariance = track.smoother.marginalCovariance(X(track.k))
        # The velocity's marginal only feeds the one-frame prediction (times dt^2) and changes slowly
        # once a track has settled: refreshing it every few frames saves a back-substitution a frame.
        if track.k % _VELOCITY_COVARIANCE_EVERY == 0 or track.k < _VELOCITY_COVARIANCE_EVERY:
            track.velocity_covariance = track.smoother.marginalCovariance(V(track.k))

    def _predict(self, track: _Track, t: float) -> tuple[gtsam.Pose3, np.ndarray]:
        """Constant-velocity prediction of X at t with a first-order covariance (WNOA process noise)."""
        dt = t - track.t
        pose = track.pose.compose(gtsam.Pose3.Expmap(track.velocity * dt))
        covariance = track.covariance + dt**2 * track.velocity_covariance + np.diag(self.q) * dt**3 / 3.0
        return pose, covariance

    def _gate(self, track: _Track, observation: BodyObservation, t: float) -> tuple[bool, float]:
        """Chi-square test of the frame's detections against the prediction.

        Returns whether they pass, and the largest whitened residual at the
        prediction (how far the graph's first linearisation point is from them).

        Innovation ``y = z - h(T_pred)`` of every detection, whitened by its
        sigma, with covariance ``S = J C J^T + I`` (``C`` the predicted pose
        covariance in the contract's convention, ``J`` the whitened Jacobian).
        One linearisation, no fitting: the per-frame pose is only fitted when
        this fails.
        """
        predicted, predicted_cov = self._predict(track, t)
        R, position, covariance = gtsam_to_contract(predicted, predicted_cov)
        obs = observation.observations
        whitened = StereoObservations(obs.model, obs.uv_left, obs.uv_right, self._pixel_sigma(obs.sigma_left),
                                      self._pixel_sigma(obs.sigma_right))
        r, J = residuals_and_jacobian(self.rig, whitened, R, position)
        S = J @ covariance @ J.T + np.eye(len(r))
        return float(r @ np.linalg.solve(S, r)) <= self._gate_level(len(r)), float(np.abs(r).max())

    def _gate_level(self, dof: int) -> float:
        if dof not in self._gate_levels:
            self._gate_levels[dof] = float(chi2.ppf(self.config.tracking.gate_probability, dof))
        return self._gate_levels[dof]

    def _extend(self, track: _Track, body: BodyModel, observation: BodyObservation, t: float,
                residual_at_prediction: float = np.inf) -> list[PoseEstimate]:
        """Add frame t to the graph; returns the frames that leave the window (smoothed, final)."""
        lag = self.config.smoother.lag
        leaving = []
        while track.window and track.window[0][1] < t - lag:
            leaving.append(track.window.popleft())
        smoothed = self._smoothed(track, body, leaving)
        k = track.k + 1
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        # Start from the constant-velocity prediction, not the per-frame fit: a wrong marker that
        # pulled the fit would start with a small residual and keep its full weight, while from the
        # prediction its residual is large and the robust kernel down-weights it from the first step.
        predicted, _ = self._predict(track, t)
        values.insert(X(k), predicted)
        values.insert(V(k), track.velocity)
        graph.add(gtsam.WnoaMotionFactorPose3(gtsam.StateData(X(k - 1), V(k - 1), track.t),
                                              gtsam.StateData(X(k), V(k), t), self.q))
        self._measurement_factors(observation, k, graph)
        stamps = {X(k): t, V(k): t}
        stamps.update({L(i): t for i in range(len(body))})
        track.smoother.update(graph, values, stamps)
        # iSAM2 takes one Gauss-Newton step per update, linearised where the new pose started (the
        # prediction). When the prediction misses the detections by more than their noise, the robust
        # weights evaluated there under-count the frame's information and the pose is a step short of
        # the optimum: a second, empty update relinearises at the new estimate. Within a sigma the
        # problem is linear to well below the noise and the weights are those of the optimum.
        if residual_at_prediction > _ONE_STEP_RESIDUAL:
            track.smoother.update()
        track.k, track.t, track.t_seen = k, t, t
        track.window.append((k, t, observation.marker_index))
        self._read_back(track)
        return smoothed

    def _smoothed(self, track: _Track, body: BodyModel, frames: list) -> list[PoseEstimate]:
        if not frames:
            return []
        out = []
        for k, t, markers in frames:
            R, position, covariance = gtsam_to_contract(track.smoother.calculateEstimatePose3(X(k)),
                                                         track.smoother.marginalCovariance(X(k)))
            out.append(estimate_from_pose(body.name, t, R, position, covariance, True, markers, "smoothed"))
        return out

    def _estimate(self, body: BodyModel, track: _Track, t: float, valid: bool, markers: np.ndarray,
                  kind: str) -> PoseEstimate:
        if valid:
            pose, covariance = track.pose, track.covariance
        else:
            pose, covariance = self._predict(track, t)
        R, position, cov = gtsam_to_contract(pose, covariance)
        return estimate_from_pose(body.name, t, R, position, cov, valid, markers, kind)

    # -- the public step ------------------------------------------------------
    def update(self, measurement: FrameMeasurement) -> tuple[list[PoseEstimate], list[PoseEstimate]]:
        """One frame: (filtered estimates of the bodies tracked, smoothed estimates that became final)."""
        t = measurement.t
        tracking = self.config.tracking
        filtered: list[PoseEstimate] = []
        smoothed: list[PoseEstimate] = []
        seen = {o.body.name: o for o in measurement.bodies}
        frame_gap = 0.0 if self.last_frame_t is None else t - self.last_frame_t
        self.last_frame_t = t
        for name, body in self.bodies.items():
            track = self.tracks.get(name)
            observation = seen.get(name)
            if track is not None and frame_gap > tracking.max_frame_gap:
                # frames were lost for longer than the motion model can bridge: start again
                smoothed += self._close(name)
                track = None
            if observation is None:
                if track is None:
                    continue
                if t - track.t_seen > tracking.coast_time:
                    smoothed += self._close(name)
                    continue
                filtered.append(self._estimate(body, track, t, False, np.zeros(0, int), "predicted"))
                continue
            if track is None:
                track = self._start(body, observation, t)
                filtered.append(self._estimate(body, track, t, True, observation.marker_index, "filtered"))
                continue
            passed, residual = self._gate(track, observation, t)
            if not passed:
                fit = self._fit(observation)
                consistent = fit.dof <= 0 or fit.chi2 / fit.dof < _CONSISTENT_FIT
                track.rejections += 1
                if consistent or track.rejections >= tracking.reset_after_rejections:
                    # the body is elsewhere now (a jump), or the old track has lost it: restart from this frame
                    smoothed += self._close(name)
                    track = self._start(body, observation, t)
                    filtered.append(self._estimate(body, track, t, True, observation.marker_index, "filtered"))
                else:
                    filtered.append(self._estimate(body, track, t, False, np.zeros(0, int), "predicted"))
                continue
            track.rejections = 0
            try:
                smoothed += self._extend(track, body, observation, t, residual)
            except RuntimeError:
                # iSAM2 found the window's system indeterminate (robust weights that silenced every
                # marker of a frame, say): the window is lost, the body is not. Start again from this frame.
                smoothed += self._close(name)
                track = self._start(body, observation, t)
            filtered.append(self._estimate(body, track, t, True, observation.marker_index, "filtered"))
        return filtered, smoothed

    def _close(self, name: str) -> list[PoseEstimate]:
        """End a track; its frames still in the window become final as they are."""
        track = self.tracks.pop(name)
        return self._smoothed(track, self.bodies[name], list(track.window))

    def finish(self) -> list[PoseEstimate]:
        """End of stream: every frame left in the windows, smoothed with all there is."""
        out = []
        for name in list(self.tracks):
            out += self._close(name)
        return sorted(out, key=lambda e: (e.t, e.body))
