"""The tracking policy: per frame and body, acquire, follow, check, coast or restart.

A tracked body is **followed by prediction**: its window predicts the pose
at the new frame, the detections are associated with the predicted markers
(``mmtrack/associate.py``) and, if the frame passes a chi-square gate against
the prediction, it is added to the window. Identification
(``mmtrack/identify.py``: triangulation, every hypothesis tested) runs only when
it is needed:

* a body that is not tracked — **acquire** it when identification finds it;
* a tracked body whose frame fails association or the gate — if identification
  finds it elsewhere the body really moved (a jump, a wrong track): **restart**
  there at once, so nothing is smoothed across the jump; else **coast** on the
  prediction (``valid = False``) until ``coast_time``, then drop the track;
* every ``check_every`` frames a followed body is identified anyway (one body
  a frame, the most overdue first), and a track whose detections
  identification assigns otherwise is restarted.

The gate is the innovation's Mahalanobis distance with every detection's
noise and the prediction's covariance, at ``gate_probability``: a correct frame
is rejected with probability ``1 - gate_probability``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.stats import chi2

from mmtrack.associate import associate_and_observe, innovation_terms
from mmtrack.bodies import BodyModel
from mmtrack.config import TrackerConfig
from mmtrack.detect import Blobs
from mmtrack.estimate import PoseEstimate
from mmtrack.factors import MeasurementFactors
from mmtrack.geometry import so3_log
from mmtrack.identify import Identification, distinct_rotations
from mmtrack.observation import BodyObservation
from mmtrack.pipeline import FrameMeasurement, FramePipeline
from mmtrack.pose import residuals_and_jacobian
from mmtrack.records import fast_init
from mmtrack.rig import StereoRig
from mmtrack.smoother import BodyWindow

#: the decisions that change a track (acquire, restart, drop, a rebuilt window) at INFO; gate rejections at DEBUG
logger = logging.getLogger(__name__)


@fast_init
@dataclass(frozen=True)
class Followed:
    """A tracked body's frame as association found it, and how it compares with the prediction."""

    observation: BodyObservation | None  # None: too few markers associated
    passed: bool  # the chi-square gate against the prediction
    chi2: float
    residual: float  # largest whitened residual at the prediction


class TrackManager:
    """The windows of every tracked body and the decisions that feed them (see the module docstring)."""

    def __init__(self, rig: StereoRig, bodies: Sequence[BodyModel], config: TrackerConfig,
                 pipeline: FramePipeline) -> None:
        self.rig = rig
        self.bodies = list(bodies)
        self.config = config
        self.pipeline = pipeline
        self.factors = MeasurementFactors(rig, config.smoother)
        self.windows: dict[str, BodyWindow] = {}
        self.since_check: dict[str, int] = {}
        self.last_frame_t: float | None = None
        self.marker_gate = float(chi2.ppf(config.identification.marker_gate_probability, 2))
        self._gate_levels: dict[int, float] = {}
        #: counts of the decisions taken, by kind, and each body's decision on the last frame (benchmarks, tests)
        self.decisions: dict[str, int] = {}
        self.last_decisions: dict[str, str] = {}

    def _gate_level(self, dof: int) -> float:
        if dof not in self._gate_levels:
            self._gate_levels[dof] = float(chi2.ppf(self.config.tracking.gate_probability, dof))
        return self._gate_levels[dof]

    def _count(self, decision: str, name: str, t: float) -> None:
        self.decisions[decision] = self.decisions.get(decision, 0) + 1
        self.last_decisions[name] = decision
        if decision != "follow":
            # a gate rejection shows as "follow identified" (rescued by identification), "coast" or "restart"
            level = logging.DEBUG if decision in ("coast", "follow identified") else logging.INFO
            logger.log(level, "%s at t=%.6f: %s", name, t, decision)

    # -- one frame ----------------------------------------------------------------
    def update(self, left: np.ndarray, right: np.ndarray, t: float) -> tuple[list[PoseEstimate],
                                                                              list[PoseEstimate], FrameMeasurement]:
        """One stereo frame: (filtered estimates, smoothed estimates that became final, what was measured)."""
        return self.update_detected(*self.pipeline.detect(left, right), t)

    def update_detected(self, blobs_left: Blobs, blobs_right: Blobs,
                        t: float) -> tuple[list[PoseEstimate], list[PoseEstimate], FrameMeasurement]:
        """:meth:`update` on a frame already detected (detection keeps no tracking state, so it may run ahead)."""
        tracking = self.config.tracking
        smoothed: list[PoseEstimate] = []
        gap = np.inf if self.last_frame_t is None else t - self.last_frame_t
        self.last_frame_t = t
        for name in list(self.windows):
            window = self.windows[name]
            if gap > tracking.max_frame_gap or gap <= 0 or t - window.t_seen > tracking.coast_time:
                # frames lost for longer than the motion model bridges, unseen too long, or time that did not
                # advance (a looped recording, a repeated stamp: no motion model spans it): start again
                logger.info("%s at t=%.6f: track dropped (frame gap %.3f s, unseen for %.3f s)", name, t, gap,
                            t - window.t_seen)
                smoothed += self._drop(name)
        free_left, free_right = _all_free(len(blobs_left)), _all_free(len(blobs_right))
        followed: dict[str, Followed] = {}
        for name, window in self.windows.items():
            followed[name] = self._follow(window, t, blobs_left, blobs_right, free_left, free_right)
            observation = followed[name].observation
            if followed[name].passed and observation is not None:
                free_left[observation.blob_left[observation.seen_left]] = False
                free_right[observation.blob_right[observation.seen_right]] = False
        due = [name for name in followed if tracking.check_every and followed[name].passed
               and self.since_check.get(name, 0) >= tracking.check_every]
        # one check a frame, the most overdue first: bodies acquired together would otherwise all be
        # identified on the same frames, and those frames would cost a full identification per body
        checking = {max(due, key=lambda name: self.since_check[name])} if due else set()
        wanted = [b for b in self.bodies if b.name not in followed or not followed[b.name].passed
                  or b.name in checking]
        identification, matches, points = None, None, None
        if wanted:
            matches, points = self.pipeline.stereo(blobs_left, blobs_right)
            # a body being checked competes for its own detections; the others' stay claimed
            for name in checking:
                observation = followed[name].observation
                assert observation is not None  # only a followed body that passed is checked
                free_left[observation.blob_left[observation.seen_left]] = True
                free_right[observation.blob_right[observation.seen_right]] = True
            identification = self.pipeline.identifier.identify(blobs_left, blobs_right, points,
                                                               self.pipeline.row_offset, wanted, free_left, free_right)
        filtered, used = [], []
        self.last_decisions = {}
        for body in self.bodies:
            estimate, observation, lost = self._decide(body, followed.get(body.name), identification, t)
            smoothed += lost
            if estimate is not None:
                filtered.append(estimate)
            if observation is not None:
                used.append(observation)
        measurement = FrameMeasurement(t, blobs_left, blobs_right, matches, points, identification, used)
        return filtered, smoothed, measurement

    def _decide(self, body: BodyModel, followed: Followed | None, identification: Identification | None,
                t: float) -> tuple[PoseEstimate | None, BodyObservation | None, list[PoseEstimate]]:
        """The plain decision for one body: (its estimate, the observation used, frames made final)."""
        name = body.name
        window = self.windows.get(name)
        found = identification.body(name) if identification is not None else None
        if window is None:
            if found is None:
                return None, None, []
            self._count("acquire", name, t)
            return self._start(body, found, t), found, []
        assert followed is not None
        if followed.passed and followed.observation is not None:
            # identification of a followed body is its periodic check
            if found is not None and _disagree(found, followed.observation, window.predict(t)[0]):
                self._count("restart after check", name, t)
                lost = self._drop(name)
                return self._start(body, found, t), found, lost
            if found is not None:
                self.since_check[name] = 0
            self._count("follow", name, t)
            return self._extend(window, followed, t)
        if found is not None:
            R, position, covariance = window.predict(t)
            if self._agrees(found, R, position, covariance):
                # association let an outlier through (or missed markers); identification's own association
                # of the same body, at its fitted pose, keeps the track going
                self._count("follow identified", name, t)
                chi2_value, residual = self._innovation(found, R, position, covariance)
                return self._extend(window, Followed(found, True, chi2_value, residual), t)
            self._count("restart", name, t)
            lost = self._drop(name)
            return self._start(body, found, t), found, lost
        self._count("coast", name, t)
        return window.estimate(t, False, np.zeros(0, int)), None, []

    # -- the actions --------------------------------------------------------------
    def _follow(self, window: BodyWindow, t: float, blobs_left, blobs_right, free_left: np.ndarray,
                free_right: np.ndarray) -> Followed:
        """Associate the frame's detections with the window's prediction and gate them."""
        R, position, covariance = window.predict(t)
        frame = associate_and_observe(self.rig, window.body, R, position, covariance, blobs_left, blobs_right,
                                      free_left, free_right, self.config.smoother, self.marker_gate,
                                      self.pipeline.row_offset, self.config.identification.min_markers, "predicted",
                                      with_association=False)
        if not frame.enough:
            return Followed(None, False, np.inf, np.inf)
        return Followed(frame.observation, frame.innovation <= self._gate_level(2 * frame.claimed), frame.innovation,
                        frame.largest_residual)

    def _innovation(self, observation: BodyObservation, R: np.ndarray, position: np.ndarray,
                    covariance: np.ndarray) -> tuple[float, float]:
        """Chi-square of an observation against a prediction, and its largest whitened residual there.

        Innovation ``y = z - h(T_pred)`` of every detection whitened by its sigma,
        with covariance ``S = J C J^T + I`` (``C`` the predicted pose covariance,
        ``J`` the whitened Jacobian): one linearisation, no fitting.
        """
        r, J = residuals_and_jacobian(self.rig, observation.centres(self.rig), R, position)
        return innovation_terms(np.ascontiguousarray(r), np.ascontiguousarray(J), np.ascontiguousarray(covariance))

    def _agrees(self, found: BodyObservation, R: np.ndarray, position: np.ndarray, covariance: np.ndarray) -> bool:
        """Whether an identified pose lies where the prediction says, within both uncertainties (not a jump)."""
        fit = found.fit
        assert fit is not None
        difference = np.concatenate([fit.t - position, so3_log(fit.R @ R.T)])
        return float(difference @ np.linalg.solve(covariance + fit.covariance, difference)) <= self._gate_level(6)

    def _start(self, body: BodyModel, observation: BodyObservation, t: float) -> PoseEstimate:
        window = BodyWindow(body, self.factors, self.config.smoother, observation, t)
        self.windows[body.name] = window
        self.since_check[body.name] = 0
        return window.estimate(t, True, observation.marker_index)

    def _extend(self, window: BodyWindow, followed: Followed,
                t: float) -> tuple[PoseEstimate, BodyObservation, list[PoseEstimate]]:
        observation = followed.observation
        assert observation is not None
        name = window.body.name
        self.since_check[name] = self.since_check.get(name, 0) + 1
        try:
            lost = window.add(observation, t, followed.residual)
        except RuntimeError:
            # iSAM2 found the window's system indeterminate (robust weights that silenced every marker of a
            # frame, say): the window is lost, the body is not. Start again from this frame, fitted per frame.
            from mmtrack.observation import fit_observation

            logger.info("%s at t=%.6f: the window's system was indeterminate; started again from this frame",
                        name, t)
            R, position, _ = window.predict(t)
            fit = fit_observation(self.rig, observation, R, position, self.config.pose.refine)
            lost = self._drop(name)
            return self._start(window.body, replace(observation, fit=fit), t), observation, lost
        return window.estimate(t, True, observation.marker_index), observation, lost

    def _drop(self, name: str) -> list[PoseEstimate]:
        self.since_check.pop(name, None)
        return self.windows.pop(name).close()

    def keep_smoothed(self, config: TrackerConfig) -> None:
        """Switch to a configuration that keeps smoothed estimates, open windows included."""
        self.config = config
        for window in self.windows.values():
            window.settings = config.smoother

    def finish(self) -> list[PoseEstimate]:
        """End of stream: every frame left in the windows, smoothed with all there is."""
        out = []
        for name in list(self.windows):
            out += self._drop(name)
        return sorted(out, key=lambda e: (e.t, e.body))


def _all_free(count: int) -> np.ndarray:
    """(count,) True: no detection claimed yet (``np.ones`` is a Python function: 1.6 us against 0.7)."""
    free = np.empty(count, np.bool_)
    free.fill(True)
    return free


def _disagree(found: BodyObservation, followed: BodyObservation, followed_R: np.ndarray) -> bool:
    """Whether identification makes some detection of the followed body another marker (or none of its markers),
    or puts the body in the other minimum of a flat body's pose (the same detections, a flip apart)."""
    assert found.fit is not None
    if distinct_rotations(found.fit.R, followed_R):
        return True
    for side in ("left", "right"):
        ours = {int(j): int(m) for m, j in zip(followed.marker_index, getattr(followed, f"blob_{side}"), strict=True)
                if j >= 0}
        theirs = {int(j): int(m) for m, j in zip(found.marker_index, getattr(found, f"blob_{side}"), strict=True)
                  if j >= 0}
        if any(j in ours and ours[j] != m for j, m in theirs.items()):
            return True
        if theirs and not set(theirs) & set(ours):
            return True
    return False
