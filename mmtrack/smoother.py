"""One body's sliding-window factor graph: its observations in, smoothed poses with covariances out.

iSAM2, with the frames older than the lag marginalised out every few updates
(:meth:`BodyWindow._marginalize`). Variables, per frame k:

* ``X(k)``: ``Pose3`` of the **left camera in the body frame**, ``T_body_left``
  (the inverse of the output ``T_left_body``). This is GTSAM's own setting —
  a moving camera observing landmarks — with the body's frame as the world.
* ``V(k)``: its velocity, the ``Pose3`` tangent (angular, linear) in X's frame.

The markers (``smoother.markers``):

* ``auto`` (default): ``estimated`` for a body whose file states its markers'
  sigmas (measured by ``define``/``refine``), else ``fixed``.
* ``fixed``: constants, at the body file's positions. Each frame's
  factors are on X alone (``MeasurementFactors.add_fixed``: the projection
  factors of both cameras, linearised in the marker's camera-frame point), and
  the file's uncertainty (``marker_sigma``, else ``landmark_sigma``) is added
  to each estimate's covariance as a *consider* covariance: it is the same
  error in every frame, so the window's averaging must not shrink it. Updates
  cost the same whatever the window's length.
* ``estimated``: ``L(i)``, the body-frame position of marker i, are variables
  held by that uncertainty as a prior and refined by the window's frames
  (``GenericStereoFactor3D`` where both cameras saw a marker, a projection
  factor where one did). Every frame of the window then shares the markers,
  and each iSAM2 update re-eliminates them all: its cost grows with the frames
  in the lag (0.29 / 0.47 / 0.84 / 1.59 ms an update at 30 / 60 / 120 / 240 fps,
  lag 0.3 s, four markers; 0.2-0.3 ms fixed).

Factors, besides: robust kernels on every measurement, and a **constant-velocity
prior** (``WnoaMotionFactorPose3``, white noise on acceleration with power
spectral densities ``q``) between consecutive frames, so timestamps may be
irregular.

What to do with a frame — extend, coast, restart — is the tracking policy's
(``mmtrack/tracking.py``); a window only holds one track.

Covariances: GTSAM's marginal of ``X(k)`` is in X's tangent space (rotation
first, camera frame, right perturbation). With ``T = X^-1`` and
``X exp(xi) = (exp(-xi) T)^-1``, the contract's left perturbation of T is
``dtheta = -omega``, ``dt = [t]x omega - v`` (t = T's translation); that linear
map converts the covariance.
"""

from __future__ import annotations

import functools
from collections import deque
from collections.abc import Callable

import gtsam
import numba
import numpy as np
from gtsam.symbol_shorthand import L, V, X

from mmtrack.bodies import BodyModel
from mmtrack.config import SmootherConfig
from mmtrack.estimate import PoseEstimate
from mmtrack.factors import MeasurementFactors
from mmtrack.geometry import quaternion_of_matrix, se3, skew
from mmtrack.observation import BodyObservation
from mmtrack.pose import StereoObservations, fitted_start

#: prior on the first velocity of a track: the body may already be moving
_FIRST_VELOCITY_SIGMA = np.array([2.0, 2.0, 2.0, 3.0, 3.0, 3.0])  # rad/s, m/s
#: iSAM2 relinearises a variable whose update moved it further than this (tangent units). A pose: its factors
#: are kept linear in it meanwhile, wrong by their second order, (1/2) |d2u/dp2| delta^2: ~3e-5 px for a marker
#: 1 m away and a pose moved 5e-4 m, thousandths of the finest detection's sigma, and poses move that far within
#: a window only where their own sigma is as large (far bodies, whose curvature is smaller still). What the
#: threshold costs is the robust weights, held where a frame was last linearised: at 1e-3 the smoothed error
#: rose 3 % on the generalization suite; at 3e-4 its figures and the experiment's tables printed as at 1e-4,
#: while an update relinearised 5.6 variables instead of 7.4 and re-eliminated 9.8 instead of 11.3; at 5e-4
#: they print as at 3e-4 (the position error summed over its 265 bodies +0.02 %, the quick experiment's
#: mmtrack rows within 0.6 %), and a followed frame takes 20 us less.
_RELINEARIZE_POSE = 5e-4
#: ...a marker of the body (``smoother.markers: estimated``), shared by every frame of the window
_RELINEARIZE_MARKER = 1e-4
#: ...and velocities (rad/s, m/s). The motion prior is linear in them: only its Jacobians in the poses depend on a
#: velocity, by half of it (d(J_r^-1(xi) v)/dxi), so a velocity 0.1 off its linearisation point misweights a pose
#: step of 1e-3 by 5e-5 rad/s, a ten-thousandth of the prior's own sigma over a frame. At 1e-4, an update
#: relinearised 16 of the window's ~22 variables and re-eliminated 18, on generated scenes; with this, 7 and 11
#: (no velocity at all), and a tracked frame takes a sixth less.
_RELINEARIZE_VELOCITY = 0.1
#: A pose is held at its linearisation point (iSAM2's ``noRelinKeys``) once it is this many frames old, where
#: :func:`holdable`. Each new frame moves the one before it from its start to the window's optimum, and the next
#: by the smoothing it brings: those two are relinearised as above. Later a pose still drifts past the threshold
#: as frames accumulate, and each pose relinearised that deep re-eliminates its frame and every newer one: on
#: the bench's frames X(k-3) was relinearised in 115 updates of 140 and older poses in 45. Held, an update there
#: relinearises 4.2 poses instead of 7.6 and re-eliminates 8.2 variables instead of 11.1, and a followed frame
#: takes 0.965x as long (30 alternating pairs in one process). The experiment's tables (3 repetitions) print
#: every mmtrack cell within 0.52 % of the unheld window's (32 of 60 the same); on 60 generated scenes the
#: summed filtered error moved by -0.23 %, the smoothed by -1.4 %, the NEES by +0.05 %.
_HELD_AFTER = 2
#: ...if the second-order term of its rotation's uncertainty, in pixels, is under this share of its finest
#: detection's sigma (:func:`holdable`). Held without that test, far bodies' rotations went wrong: the quick
#: experiment's q_err at 2.23 m head-on rose by 17 %.
_HELD_NONLINEARITY = 0.25
#: whitened residual at the prediction below which one iSAM2 step is converged
_ONE_STEP_RESIDUAL = 3.0
#: iterations of a frame's robust fit, the start of a frame the prediction misses
_START_ITERATIONS = 5
#: frames between refreshes of the velocity's marginal covariance
_VELOCITY_COVARIANCE_EVERY = 5
#: frames between marginalisations: the window keeps everything for this many updates, then lets go at once of
#: what is older than the lag (so it spans the lag to the lag plus this many frames, never less). With the
#: markers fixed an update's cost does not depend on the window's length, and each marginalisation costs ~110 us
#: (its check of the tree, 65 us, and GTSAM's own): a followed frame took 3 % less at 20 than at 5, 10 between.
#: With the markers as variables every update re-eliminates every frame of the window: fewer frames win there.
_MARGINALIZE_EVERY_FIXED = 20
_MARGINALIZE_EVERY_ESTIMATED = 5


def _pose_insertion() -> Callable[[gtsam.Values, int, gtsam.Pose3], None]:
    """``Values.insert`` of a Pose3 by its keyword names where this GTSAM takes them, else positionally.

    Positionally, pybind11 tries the nine overloads before Pose3's in turn, and each failed one costs ~1 us
    (11 us an insert, against 7 by keyword): a frame's largest single glue cost. The names (``j``,
    ``pose3``) are those of GTSAM's wrapper; a build that renamed them is caught here, once.
    """
    try:
        gtsam.Values().insert(j=0, pose3=gtsam.Pose3())
    except TypeError:
        return lambda values, key, pose: values.insert(key, pose)
    return lambda values, key, pose: values.insert(j=key, pose3=pose)


_insert_pose = _pose_insertion()


@functools.cache
def _isam2_params() -> gtsam.ISAM2Params:
    """Every window's iSAM2 settings, built once: ``ISAM2`` copies them, and building them (the threshold map
    from numpy) cost 25-90 us of each track's start, on the frames that re-acquire a body."""
    params = gtsam.ISAM2Params()
    thresholds = gtsam.ISAM2ThresholdMap()
    for symbol, threshold, dimension in (("x", _RELINEARIZE_POSE, 6), ("v", _RELINEARIZE_VELOCITY, 6),
                                         ("l", _RELINEARIZE_MARKER, 3)):
        thresholds.insert((symbol, np.full(dimension, threshold)))
    params.setRelinearizeThreshold(thresholds)
    params.relinearizeSkip = 1
    # Marginalisation removes old factors but iSAM2, by default, never reuses their slots: the graph and every
    # update's cost grow with the stream (1.5 -> 6.5 ms an update over 40k frames). Reusing them keeps both
    # flat for hours.
    params.findUnusedFactorSlots = True
    return params


def _tangent_map(t: np.ndarray) -> np.ndarray:
    """M with ``(dt, dtheta) = M (omega, v)``: GTSAM's right perturbation of X = T_body_left → the contract's
    left perturbation of T_left_body = X^-1 (translation t), to first order."""
    M = _TANGENT_MAP_BASE.copy()
    M[:3, :3] = skew(t)
    return M


_TANGENT_MAP_BASE = np.block([[np.zeros((3, 3)), -np.eye(3)], [-np.eye(3), np.zeros((3, 3))]])


@numba.njit(cache=True, nogil=True)
def _contract_covariance(t: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``M C M^T`` with ``M = [[[t]x, -I], [-I, 0]]`` (:func:`_tangent_map`), block by block: with
    ``S = [t]x`` and C's blocks (omega, v), ``cov(dt) = S Cww S^T - S Cwv - Cvw S^T + Cvv``,
    ``cov(dt, dtheta) = Cvw - S Cww``, ``cov(dtheta) = Cww``. Compiled: two 6x6 products through numpy
    cost more than the rest of a frame's read-back."""
    S = np.zeros((3, 3))
    S[0, 1], S[0, 2], S[1, 0], S[1, 2], S[2, 0], S[2, 1] = -t[2], t[1], t[2], -t[0], -t[1], t[0]
    A = np.empty((3, 6))  # the first three rows of M C: S [Cww, Cwv] - [Cvw, Cvv]
    for r in range(3):
        for c in range(6):
            A[r, c] = S[r, 0] * C[0, c] + S[r, 1] * C[1, c] + S[r, 2] * C[2, c] - C[3 + r, c]
    out = np.empty((6, 6))
    for r in range(3):
        for c in range(3):
            # (M C M^T)[r, c] = (M C)[r] . M[c]: M's row c is (S[c], -e_c)
            out[r, c] = A[r, 0] * S[c, 0] + A[r, 1] * S[c, 1] + A[r, 2] * S[c, 2] - A[r, 3 + c]
            out[r, 3 + c] = -A[r, c]  # M's row 3 + c is (-e_c, 0)
            out[3 + c, r] = out[r, 3 + c]
            out[3 + r, 3 + c] = C[r, c]
    return out


@numba.njit(cache=True, nogil=True)
def _estimate_terms(R: np.ndarray, t: np.ndarray, covariance: np.ndarray,
                    consider: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An estimate's quaternion (:func:`mmtrack.geometry.quaternion_of_matrix`) and contract covariance
    (:func:`_contract_covariance`) plus its consider covariance, from T_left_body's R and t and X's marginal."""
    contract = _contract_covariance(t, covariance)
    for i in range(6):
        for j in range(6):
            contract[i, j] += consider[i, j]
    return quaternion_of_matrix(R), contract


@numba.njit(cache=True, nogil=True)
def _predicted_covariance(C: np.ndarray, C_velocity: np.ndarray, Q: np.ndarray, dt2: float, dt3: float) -> np.ndarray:
    """``C + dt^2 C_v + Q dt^3 / 3``, element by element in numpy's order (the same bits): four whole-array
    steps and np.diag were most of a prediction's numpy time."""
    out = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            out[i, j] = (C[i, j] + dt2 * C_velocity[i, j]) + Q[i, j] * dt3 / 3.0
    return out


@numba.njit(cache=True, nogil=True)
def _predicted_covariances(C: np.ndarray, C_velocity: np.ndarray, Q: np.ndarray, dt2: float, dt3: float,
                           t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_predicted_covariance` and its :func:`_contract_covariance` at T_left_body's translation t."""
    predicted = _predicted_covariance(C, C_velocity, Q, dt2, dt3)
    return predicted, _contract_covariance(t, predicted)


def gtsam_to_contract(T_body_left: gtsam.Pose3, covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """X = T_body_left with its GTSAM marginal → (R, t, covariance) of T_left_body in the contract's convention."""
    T = T_body_left.inverse()
    t = T.translation()
    return T.rotation().matrix(), t, _contract_covariance(t, np.ascontiguousarray(covariance, dtype=np.float64))


def contract_to_gtsam(T_left_body: np.ndarray, covariance: np.ndarray) -> tuple[gtsam.Pose3, np.ndarray]:
    """The inverse of :func:`gtsam_to_contract`."""
    M_inverse = np.linalg.inv(_tangent_map(T_left_body[:3, 3]))
    return gtsam.Pose3(T_left_body).inverse(), M_inverse @ covariance @ M_inverse.T


def leaves_of(tree: str, keys: set[str]) -> bool:
    """Whether iSAM2 can marginalise ``keys`` out of its Bayes tree (``ISAM2.dot()``, keys named by GTSAM's
    default formatter): whether they are leaves.

    That is what ``ISAM2::marginalizeLeaves`` assumes: every clique below a clique
    holding one of them holds them alone, and within a clique they were eliminated
    first (its conditional is split after its leading keys). ``dot()`` lists the
    cliques depth first from the root, so a clique's descendants follow it; this
    asks, more strictly, that every clique after the first holding one of ``keys``
    holds them alone. A window's tree is a chain of frames, where the two agree;
    a branched tree may be refused that could have been marginalised, never the
    reverse.
    """
    seen = False
    for label in tree.split('[label="')[1:]:
        names = label.split('"', 1)[0].split(" : ", 1)[0].split(", ")
        leaving = sum(name in keys for name in names)
        if seen and leaving < len(names):
            return False
        if leaving and not seen:
            if not keys.issuperset(names[:leaving]):
                return False
            seen = True
    return True


def holdable(rotation_covariance_trace: float, focal_px: float, finest_sigma_px: float) -> bool:
    """Whether a pose's factors stay linear in it, held where it was linearised, to within
    ``_HELD_NONLINEARITY`` of its finest detection's sigma.

    The factors are linear in X's translation; its rotation omega moves a marker at p in the camera frame by
    ``omega x p`` to first order and by ``|omega|^2 |p| / 2`` to second, which the image sees as
    ``f |omega|^2 / 2`` pixels whatever the range. A pose moves after it is held by less than its own sigma,
    so that term is bounded with ``|omega|^2`` at the trace of the rotation's marginal covariance (the sum of
    its eigenvalues: an upper bound). On the bench's frames it is 0.17 of the finest sigma (median), 0.08 for the
    experiment's static body at 0.9 m, 0.39 at 1.34 m and 4.0 at 2.23 m.
    """
    return 0.5 * focal_px * rotation_covariance_trace < _HELD_NONLINEARITY * finest_sigma_px


def marker_sigmas(body: BodyModel, settings: SmootherConfig) -> np.ndarray:
    """(M, 3) how well the body file knows each marker: its own sigmas where the file gives them, else
    ``landmark_sigma`` along every axis."""
    if body.marker_sigma is None:
        return np.full((len(body), 3), settings.landmark_sigma)
    return np.asarray(body.marker_sigma, dtype=np.float64)


def fixed_markers(body: BodyModel, settings: SmootherConfig) -> bool:
    """Whether a window holds the body's markers fixed (``smoother.markers``).

    ``auto``: a file that states its markers' sigmas had them measured (``mmtrack define`` / ``refine``), and
    those errors can be a good part of what a frame measures up close (a take refined at 4 m, tracked at
    0.75 m: 8.8x the exact file's error with them fixed, 1.0-3x refined in the window); a file without them
    is taken as exact to ``landmark_sigma`` and held fixed, at an update cost flat in the lag.
    """
    if settings.markers == "auto":
        return body.marker_sigma is None
    return settings.markers == "fixed"


class BodyWindow:
    """The fixed-lag window of one tracked body.

    Attributes:
        k: index of the newest frame in the window.
        t: its time; ``t_seen`` the time the body was last measured.
        pose, velocity, covariance: the newest frame's estimate (GTSAM's convention) and X's marginal.
    """

    def __init__(self, body: BodyModel, factors: MeasurementFactors, settings: SmootherConfig,
                 observation: BodyObservation, t: float) -> None:
        """Start a track from an observation with a per-frame pose (``observation.fit``)."""
        assert observation.fit is not None, "a track starts from a fitted pose"
        self.body = body
        self.factors = factors
        self.settings = settings
        self.q = np.array([settings.angular_acceleration_noise**2] * 3 + [settings.acceleration_noise**2] * 3)
        self.smoother = gtsam.ISAM2(_isam2_params())
        #: frames past the lag, still in the graph until the next marginalisation
        self._past_lag: deque[int] = deque()
        #: the poses held at their linearisation point (_HELD_AFTER), and the frames to hold once they are that old
        self._held = gtsam.KeyList()
        self._to_hold: deque[int] = deque()
        self._focal_px = float(factors.rig.left.K[0, 0])
        self.k, self.t, self.t_seen = 0, t, t
        #: the prediction kept for (newest frame, t): its GTSAM form and its contract form
        self._prediction: tuple[tuple[int, float], tuple[tuple[gtsam.Pose3, np.ndarray],
                                                          tuple[np.ndarray, np.ndarray, np.ndarray]]] | None = None
        self._process_noise = np.diag(self.q)
        self.window: deque[tuple[int, float, np.ndarray, np.ndarray]] = deque()  # (k, t, markers, consider)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        pose = gtsam.Pose3(se3(observation.fit.R, observation.fit.t)).inverse()  # X = T_body_left
        _insert_pose(values, X(0), pose)
        values.insert(V(0), np.zeros(6))
        graph.add(gtsam.PriorFactorVector(V(0), np.zeros(6), gtsam.noiseModel.Diagonal.Sigmas(_FIRST_VELOCITY_SIGMA)))
        self.marker_sigma = marker_sigmas(body, settings)
        self.fixed_markers = fixed_markers(body, settings)
        self._marginalize_every = _MARGINALIZE_EVERY_FIXED if self.fixed_markers else _MARGINALIZE_EVERY_ESTIMATED
        if not self.fixed_markers:
            for i, marker in enumerate(body.markers):
                values.insert(L(i), gtsam.Point3(marker))
                graph.add(gtsam.PriorFactorPoint3(L(i), gtsam.Point3(marker),
                                                  gtsam.noiseModel.Diagonal.Sigmas(self.marker_sigma[i])))
        consider = self._add_measurements(graph, observation, 0, se3(observation.fit.R, observation.fit.t))
        self.smoother.update(graph, values)
        self.window.append((0, t, observation.marker_index, consider))
        self._read_back()
        self._mark_holdable(observation.centres(factors.rig))

    def _add_measurements(self, graph: gtsam.NonlinearFactorGraph, observation: BodyObservation, k: int,
                          T_left_body: np.ndarray, centres: StereoObservations | None = None) -> np.ndarray:
        """Frame k's measurement factors (markers fixed, or as variables); returns the frame's consider
        covariance (zero where the markers are variables: their prior carries it)."""
        if self.fixed_markers:
            return self.factors.add_fixed(graph, observation, X(k), T_left_body,
                                          self.marker_sigma[observation.marker_index], centres)
        self.factors.add(graph, observation, X(k), L, centres)
        return np.zeros((6, 6))

    @property
    def consider(self) -> np.ndarray:
        """The newest frame's consider covariance (:func:`mmtrack.factors.consider_covariance`)."""
        return self.window[-1][3]

    def _read_back(self) -> None:
        self.pose = self.smoother.calculateEstimatePose3(X(self.k))
        self.velocity = self.smoother.calculateEstimateVector(V(self.k))
        self.covariance = self.smoother.marginalCovariance(X(self.k))
        # The velocity's marginal only feeds the one-frame prediction (times dt^2) and changes slowly
        # once a track has settled: refreshing it every few frames saves a back-substitution a frame.
        if self.k % _VELOCITY_COVARIANCE_EVERY == 0 or self.k < _VELOCITY_COVARIANCE_EVERY:
            self.velocity_covariance = self.smoother.marginalCovariance(V(self.k))

    def _kept_prediction(self, t: float) -> tuple[tuple[gtsam.Pose3, np.ndarray], tuple[np.ndarray, np.ndarray,
                                                                                       np.ndarray]]:
        if self._prediction is None or self._prediction[0] != (self.k, t):
            self._prediction = ((self.k, t), self._predict(t))
        return self._prediction[1]

    def predict_gtsam(self, t: float) -> tuple[gtsam.Pose3, np.ndarray]:
        """Constant-velocity prediction of X at t with a first-order covariance (WNOA process noise).

        Kept for the newest frame and t: the gate and the new frame's start both use it.
        """
        return self._kept_prediction(t)[0]

    def _predict(self, t: float) -> tuple[tuple[gtsam.Pose3, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The prediction at t in GTSAM's form and in the contract's (:func:`gtsam_to_contract`), both at once:
        every followed frame asks for both, and their covariances are one compiled call."""
        dt = t - self.t
        pose = self.pose.compose(gtsam.Pose3.Expmap(self.velocity * dt))
        T = pose.inverse()
        translation = T.translation()
        covariance, contract = _predicted_covariances(self.covariance, self.velocity_covariance, self._process_noise,
                                                      dt**2, dt**3, translation)
        return (pose, covariance), (T.rotation().matrix(), translation, contract)

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The prediction at t as (R, t, covariance) of T_left_body in the contract's convention (kept with
        :meth:`predict_gtsam`'s: association, the checks and a restart ask for it; its arrays are shared)."""
        return self._kept_prediction(t)[1]

    def add(self, observation: BodyObservation, t: float, residual_at_prediction: float = np.inf) -> list[PoseEstimate]:
        """Add frame t; returns the frames that leave the window (smoothed, final)."""
        leaving = []
        while self.window and self.window[0][1] < t - self.settings.lag:
            leaving.append(self.window.popleft())
            self._past_lag.append(leaving[-1][0])
        smoothed = self._smoothed(leaving)
        k = self.k + 1
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        predicted, _ = self.predict_gtsam(t)
        centres = observation.centres(self.factors.rig)
        start = predicted
        if residual_at_prediction > _ONE_STEP_RESIDUAL:
            start, residual_at_prediction = self._robust_start(predicted, centres)
        _insert_pose(values, X(k), start)
        values.insert(V(k), self.velocity)
        graph.add(gtsam.WnoaMotionFactorPose3(gtsam.StateData(X(k - 1), V(k - 1), self.t),
                                              gtsam.StateData(X(k), V(k), t), self.q))
        consider = self._add_measurements(graph, observation, k, start.inverse().matrix(), centres)
        aged = k - _HELD_AFTER
        if self._to_hold and self._to_hold[0] == aged:
            self._to_hold.popleft()
            self._held.push_back(X(aged))
        self.smoother.update(graph, values, noRelinKeys=self._held)
        if k % self._marginalize_every == 0 and self._past_lag:
            self._marginalize(k)
        # iSAM2 takes one Gauss-Newton step per update, linearised where the new pose started. Where even the
        # robust start misses the detections by more than their noise (an outlier, too few detections to fit),
        # the robust weights evaluated there under-count the frame's information and the pose is a step short
        # of the optimum: a second, empty update relinearises at the new estimate.
        if residual_at_prediction > _ONE_STEP_RESIDUAL:
            # iSAM2 keeps an update's new variables last (at the root); an empty update has none, and would let
            # frame k go anywhere: it is kept last here too (see _marginalize)
            newest = gtsam.KeyGroupMap()
            newest.insert2(X(k), 1)
            newest.insert2(V(k), 1)
            self.smoother.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], newest, self._held)
        self.k, self.t, self.t_seen = k, t, t
        self.window.append((k, t, observation.marker_index, consider))
        self._read_back()
        self._mark_holdable(centres)
        return smoothed

    def _mark_holdable(self, centres: StereoObservations) -> None:
        """Queue the newest frame to be held once it is ``_HELD_AFTER`` frames old, if :func:`holdable`."""
        sigmas = [s for s in centres.sigma_left.tolist() + centres.sigma_right.tolist() if s == s]  # NaN: unseen
        C = self.covariance
        if sigmas and holdable(float(C[0, 0] + C[1, 1] + C[2, 2]), self._focal_px, min(sigmas)):
            self._to_hold.append(self.k)

    def _marginalize(self, k: int) -> None:
        """Marginalise the frames past the lag out of the graph (newest frame k).

        iSAM2 can only marginalise leaves of its Bayes tree (:func:`leaves_of`). Its default
        ordering puts each update's new frame at the root and, on this chain of
        frames, eliminates the re-eliminated ones oldest first (the old end of the
        chain has the fewest neighbours), so the leaving frames, the oldest, are the
        leaves, and the newest frame stays at the root, where its marginal
        covariance is cheapest. (GTSAM's ``IncrementalFixedLagSmoother``
        re-orders the whole window at each marginalisation instead, leaving the
        newest frame anywhere: its marginalising frames cost 1.5x a plain one.)
        The tree is checked before each marginalisation, because a release build of
        GTSAM does not check and would corrupt the window; where it fails, the
        whole window is re-eliminated with the leaving frames first, which makes
        them leaves by construction.
        """
        leaving = []
        while self._past_lag:
            j = self._past_lag.popleft()
            leaving += [X(j), V(j)]
            self._held.remove(X(j))
            # under 1 / lag frames a second, a frame can leave before it is old enough to be held
            while self._to_hold and self._to_hold[0] <= j:
                self._to_hold.popleft()
        if not leaves_of(self.smoother.dot(), {gtsam.DefaultKeyFormatter(key) for key in leaving}):
            self._eliminate_first(leaving, k)
        keys = gtsam.KeyList()
        for key in leaving:
            keys.push_back(key)
        self.smoother.marginalizeLeaves(keys)

    def _eliminate_first(self, leaving: list[int], k: int) -> None:
        """Re-eliminate the whole window with ``leaving`` first and frame k last (the fallback of
        :meth:`_marginalize`): every variable eliminated before a leaving one is then leaving too."""
        groups, everything = gtsam.KeyGroupMap(), gtsam.KeyList()
        for key in self.smoother.getLinearizationPoint().keys():
            groups.insert2(key, 1)
            everything.push_back(key)
        for key in leaving:
            groups.erase(key)
            groups.insert2(key, 0)
        for key in (X(k), V(k)):
            groups.erase(key)
            groups.insert2(key, 2)
        # held where they are: the re-elimination changes the order, not the linearisation
        self.smoother.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], groups, everything, everything)

    def _robust_start(self, predicted: gtsam.Pose3, centres: StereoObservations) -> tuple[gtsam.Pose3, float]:
        """Where a frame that the prediction misses should start: its own robust fit from the prediction.

        The prediction is a few pixel sigmas off whenever the body accelerates,
        and the detections (sigmas of hundredths of a pixel) outweigh it, so the
        window's optimum lies near the frame's own fit. Starting there, iSAM2's
        one step lands on it, with the robust weights of the optimum — where a
        start at the prediction needs a second update. The fit is reweighted
        with Cauchy's kernel so that a wrong detection cannot pull the start
        (its residual stays large, and the caller relinearises as before).
        Returns the start and the largest whitened residual there.
        """
        rig = self.factors.rig
        T = predicted.inverse()  # T_left_body
        width = 0.0 if self.settings.robust_kernel == "none" else self.settings.kernel_width
        R, t, residual = fitted_start(rig, centres, T.rotation().matrix(), T.translation(), _START_ITERATIONS, width)
        return gtsam.Pose3(gtsam.Rot3(R), t).inverse(), residual

    def _smoothed(self, frames: list) -> list[PoseEstimate]:
        if not self.settings.wants_smoothed:
            return []
        out = []
        for k, t, markers, consider in frames:
            out.append(self._estimate(t, self.smoother.calculateEstimatePose3(X(k)),
                                      self.smoother.marginalCovariance(X(k)), consider, True, markers, "smoothed"))
        return out

    def estimate(self, t: float, valid: bool, markers: np.ndarray) -> PoseEstimate:
        """The newest estimate (``valid``) or the prediction at t (coasting)."""
        pose, covariance = (self.pose, self.covariance) if valid else self.predict_gtsam(t)
        return self._estimate(t, pose, covariance, self.consider, valid, markers,
                              "filtered" if valid else "predicted")

    def _estimate(self, t: float, T_body_left: gtsam.Pose3, covariance: np.ndarray, consider: np.ndarray,
                  valid: bool, markers: np.ndarray, kind: str) -> PoseEstimate:
        """:func:`gtsam_to_contract` and :func:`mmtrack.estimate.estimate_from_pose` in one compiled call, with
        the consider covariance added: the same numbers."""
        T = T_body_left.inverse()
        position = T.translation()
        quaternion, contract_covariance = _estimate_terms(
            T.rotation().matrix(), position, np.ascontiguousarray(covariance, dtype=np.float64), consider)
        return PoseEstimate(self.body.name, float(t), position, quaternion, contract_covariance, bool(valid),
                            np.asarray(markers, dtype=int), kind)

    def close(self) -> list[PoseEstimate]:
        """End the track: its frames still in the window become final as they are."""
        frames, self.window = list(self.window), deque()
        return self._smoothed(frames)
