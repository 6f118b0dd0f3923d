"""Triangulated points and detections → bodies, by testing every hypothesis the distances allow.

Distances between markers do not depend on the pose, so they propose which
points may be which markers (:func:`mmtrack.bodies.candidate_assignments`). At
long range their tolerance is centimetres wide and several assignments pass;
the images decide between them. Each hypothesis is tested:

1. its pose from its points (Kabsch), refused at once when its discs would all
   face away from the cameras that saw them (:func:`faces_away`), then every
   marker of the body associated with the detections near where that pose puts
   it (stereo or one camera);
2. the per-frame pose fitted to all of them (stereo reprojection, each detection
   weighted by its sigma), and the association redone at that pose with the
   fit's covariance (:mod:`mmtrack.associate`);
3. its **score**: the truncated chi-square over *every* marker of the body in
   view, ``min(d^2, gate)`` per marker and camera and ``gate`` for one missed,
   so that hypotheses claiming different detections are compared on the same
   markers; and a chi-square test of its own residuals.

A body is accepted with its best-scoring hypothesis only when that passes the
test and beats every conflicting hypothesis (one that makes some detection a
different marker) by ``ambiguity_chi2``; otherwise it is reported ambiguous for
that frame rather than guessed. All bodies share one search: the hypothesis of
the best fit per detection is accepted first, and no detection serves two bodies.
A body seen with only three of its markers is found as one seen with all.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numba
import numpy as np
from scipy.stats import chi2

from mmtrack.associate import Association, associate_and_observe, associate_and_refit, too_little_to_fit
from mmtrack.bodies import BodyModel, candidate_assignments, identify_bodies, pairwise_distances
from mmtrack.config import TrackerConfig
from mmtrack.detect import Blobs
from mmtrack.geometry import rotation_angle, so3_log
from mmtrack.observation import BodyObservation, RowOffsetModel, fit_observation, marker_corrections, observe
from mmtrack.pose import PoseFit, fit_pose_candidates, kabsch
from mmtrack.records import fast_init
from mmtrack.rig import StereoRig
from mmtrack.triangulate import MarkerPoints

#: two hypotheses of one body whose rotations differ by more than this are rival poses (a flip, not noise)
POSE_CONFLICT_RADIANS = 0.2


@fast_init
@dataclass(frozen=True)
class Hypothesis:
    """One tested assignment of points to a body's markers.

    Attributes:
        body: the body.
        marker_index, point_index: the assignment the distances proposed.
        observation: every detection the fitted pose claims (stereo and one-camera), with the fit.
        association: the claims per marker and camera, and their Mahalanobis distances.
        chi2, dof: the fit's residuals.
        score: truncated chi-square over every marker of the body in view (lower is better).
        passed: whether the fit passes the chi-square test.
    """

    body: BodyModel
    marker_index: np.ndarray
    point_index: np.ndarray
    observation: BodyObservation
    association: Association
    chi2: float
    dof: int
    score: float
    passed: bool

    @property
    def fit(self) -> PoseFit:
        assert self.observation.fit is not None
        return self.observation.fit

    def claims(self) -> frozenset[tuple[str, int, int]]:
        """(camera, marker, detection) of every claim (kept: the decision asks for them per rival)."""
        kept = self.__dict__.get("_claims")
        if kept is None:
            kept = frozenset((side, m, j) for side, blobs in (("left", self.association.blob_left.tolist()),
                                                             ("right", self.association.blob_right.tolist()))
                             for m, j in enumerate(blobs) if j >= 0)
            object.__setattr__(self, "_claims", kept)  # a cache, not state: the dataclass stays frozen
        return kept

    def conflicts(self, other: Hypothesis) -> bool:
        """Whether the two make some detection a different marker, some marker a different detection,
        or put the body in poses a flip apart (a flat body and its mirror image claim the same detections)."""
        if other.body is not self.body:
            return bool(self.detections() & other.detections())
        if distinct_rotations(self.fit.R, other.fit.R):
            return True
        mine, theirs = self.claims(), other.claims()
        by_marker = {(side, m): j for side, m, j in mine}
        by_detection = {(side, j): m for side, m, j in mine}
        for side, m, j in theirs:
            if by_marker.get((side, m), j) != j or by_detection.get((side, j), m) != m:
                return True
        return False

    def detections(self) -> frozenset[tuple[str, int]]:
        return frozenset((side, j) for side, _, j in self.claims())


def distinct_rotations(R_a: np.ndarray, R_b: np.ndarray) -> bool:
    """Whether two poses are different answers, not noise: their rotations differ by more than a flip (0.2 rad)."""
    return rotation_angle(R_a, R_b) > POSE_CONFLICT_RADIANS


def faces_away(rig: StereoRig, body: BodyModel, markers: np.ndarray, points: np.ndarray, covariance: np.ndarray,
               R: np.ndarray) -> bool:
    """Whether an assignment's discs, at its Kabsch rotation ``R``, all face away from both cameras.

    A disc is seen only from the front: with ``n = R n_body`` its normal and
    ``r`` the ray from a camera to it, ``c = -r.n / |r| > 0``. Every point of an
    assignment was seen by both cameras, so at the true rotation its discs have
    ``c > 0``. Kabsch's rotation is off by at most ``delta = 3 sigma / rho``
    (``sigma^2`` the largest trace of the points' covariances, ``rho`` the RMS
    distance of the markers from their centroid), which moves ``c`` by at most
    ``sin(delta)``. An assignment with ``c < -sin(delta)`` for every disc in both
    cameras names points that cannot be those markers: a mirror-image permutation
    that the distances alone allow, which would cost two pose fits to reject
    (~0.25 ms; on the first 60 generated scenes, 43 % of the assignments tested, none of
    which yielded a hypothesis).
    """
    return bool(_faces_away(body.kernel_markers[markers], np.ascontiguousarray(points, dtype=np.float64),
                            np.ascontiguousarray(covariance, dtype=np.float64), np.ascontiguousarray(R),
                            body.kernel_normal, rig.kernel_rotation, rig.kernel_translation))


@numba.njit(cache=True, nogil=True)
def _faces_away(model: np.ndarray, points: np.ndarray, covariance: np.ndarray, R: np.ndarray, body_normal: np.ndarray,
                R_rig: np.ndarray, T_rig: np.ndarray) -> bool:
    """:func:`faces_away` compiled: numpy's dozen calls on three to five points cost ~55 us, this ~1 us."""
    k = model.shape[0]
    centroid = np.zeros(3)
    for i in range(k):
        centroid += model[i]
    centroid /= k
    spread, largest = 0.0, 0.0
    for i in range(k):
        spread += np.sum((model[i] - centroid) ** 2)
        largest = max(largest, covariance[i, 0, 0] + covariance[i, 1, 1] + covariance[i, 2, 2])
    rho, sigma = np.sqrt(spread / k), np.sqrt(largest)
    if not rho > 0 or 3 * sigma >= rho * np.pi / 2:
        return False  # the rotation is not known well enough to tell
    margin = np.sin(3 * sigma / rho)
    normal = R @ body_normal
    normal_right = R_rig @ normal
    for i in range(k):
        right = R_rig @ points[i] + T_rig
        if -np.dot(points[i], normal) / np.linalg.norm(points[i]) >= -margin:
            return False
        if -np.dot(right, normal_right) / np.linalg.norm(right) >= -margin:
            return False
    return True


def _with_nearby_minimum(best: Hypothesis, near: Hypothesis) -> BodyObservation:
    """The best hypothesis's observation, its covariance widened by a nearby minimum of the same detections.

    A flat body seen nearly head-on has its mirror minimum a few degrees away,
    often within a few units of chi-square: one answer, poorly known in tilt.
    The two minima are weighed as a two-component mixture (``w = exp(-dchi2/2)``
    for the second): its covariance adds ``w / (1 + w)^2 d d^T`` to the best's,
    d the difference of their poses.
    """
    fit, other = best.fit, near.fit
    weight = float(np.exp(-0.5 * max(near.score - best.score, 0.0)))
    d = np.concatenate([other.t - fit.t, so3_log(other.R @ fit.R.T)])
    covariance = fit.covariance + weight / (1 + weight) ** 2 * np.outer(d, d)
    return replace(best.observation, fit=replace(fit, covariance=covariance))


@fast_init
@dataclass(frozen=True)
class Identification:
    """What identification found in one frame.

    Attributes:
        accepted: the observation of each body found, with its per-frame pose.
        hypotheses: every hypothesis tested, for inspection.
        ambiguous: names of bodies with passing hypotheses that could not be told apart.
    """

    accepted: list[BodyObservation]
    hypotheses: list[Hypothesis]
    ambiguous: list[str]

    def body(self, name: str) -> BodyObservation | None:
        return next((o for o in self.accepted if o.body.name == name), None)


class Identifier:
    """Configured once with the rig, the bodies and the settings; ``identify`` takes one frame's measurements."""

    def __init__(self, rig: StereoRig, bodies: Sequence[BodyModel], config: TrackerConfig) -> None:
        self.rig = rig
        self.bodies = list(bodies)
        self.config = config
        ident = config.identification
        self.marker_gate = float(chi2.ppf(ident.marker_gate_probability, 2))
        self.pixel_sigma: Callable[[np.ndarray], np.ndarray] = config.smoother.pixel_sigma
        self._test_levels: dict[int, float] = {}

    def _test_level(self, dof: int) -> float:
        if dof not in self._test_levels:
            self._test_levels[dof] = float(chi2.ppf(self.config.identification.test_probability, max(dof, 1)))
        return self._test_levels[dof]

    def identify(self, blobs_left: Blobs, blobs_right: Blobs, points: MarkerPoints,
                 row_offset: RowOffsetModel | None = None, bodies: Sequence[BodyModel] | None = None,
                 free_left: np.ndarray | None = None, free_right: np.ndarray | None = None) -> Identification:
        """Find ``bodies`` (default: all) among the detections not claimed already (``free_*`` masks)."""
        bodies = self.bodies if bodies is None else list(bodies)
        free_left = np.ones(len(blobs_left), bool) if free_left is None else free_left.copy()
        free_right = np.ones(len(blobs_right), bool) if free_right is None else free_right.copy()
        if self.config.identification.method == "distances":
            return self._by_distances(bodies, blobs_left, blobs_right, points, row_offset, free_left, free_right)
        ident = self.config.identification
        usable = free_left[points.left_index] & free_right[points.right_index] if len(points) else np.zeros(0, bool)
        if np.count_nonzero(usable) < ident.min_markers:
            # no assignment can reach min_markers markers (one point each): what the search and the decision
            # would conclude, without their cost (a coasting body's frames, a handful of points each)
            return Identification([], [], [])
        observed, tolerances = pairwise_distances(points.points, ident.distance_tolerance, points.covariance,
                                                  ident.distance_sigmas)
        hypotheses: list[Hypothesis] = []
        for body in bodies:
            for markers, chosen, _ in candidate_assignments(body.distances, observed, usable, tolerances,
                                                            ident.min_markers, ident.max_hypotheses):
                hypotheses += self._test(body, np.array(markers), np.array(chosen), blobs_left, blobs_right, points,
                                         row_offset, free_left, free_right)
        return self._decide(bodies, hypotheses, free_left, free_right)

    # -- one hypothesis ---------------------------------------------------------
    def _test(self, body: BodyModel, markers: np.ndarray, chosen: np.ndarray, blobs_left: Blobs, blobs_right: Blobs,
              points: MarkerPoints, row_offset: RowOffsetModel | None, free_left: np.ndarray,
              free_right: np.ndarray) -> list[Hypothesis]:
        """The hypothesis of one assignment: one per minimum of its pose (a flat body's mirror is a second)."""
        rig, refine = self.rig, self.config.pose.refine
        R, t = kabsch(body.markers[markers], points.points[chosen])
        if body.marker_type == "disc" and points.covariance is not None and faces_away(
                rig, body, markers, points.points[chosen], points.covariance[chosen], R):
            return []
        # the assignment's own stereo pairs first; the pose they give then finds the rest
        observation = observe(rig, body, markers, blobs_left, blobs_right, points.left_index[chosen],
                              points.right_index[chosen], marker_corrections(rig, body, R, t, row_offset),
                              self.pixel_sigma, "identified")
        starts = (fit_pose_candidates(rig, observation.centres(rig), R, t) if refine
                  else [fit_observation(rig, observation, R, t, refine=False)])
        out = []
        for start in starts:
            hypothesis = self._refine(body, markers, chosen, observation, start, blobs_left, blobs_right,
                                      row_offset, free_left, free_right)
            if hypothesis is not None:
                out.append(hypothesis)
        return out

    def _refine(self, body: BodyModel, markers: np.ndarray, chosen: np.ndarray, observation: BodyObservation,
                fit: PoseFit, blobs_left: Blobs, blobs_right: Blobs, row_offset: RowOffsetModel | None,
                free_left: np.ndarray, free_right: np.ndarray) -> Hypothesis | None:
        """Associate every marker at the fitted pose, refit (staying in its minimum), score."""
        rig, refine = self.rig, self.config.pose.refine
        min_markers = self.config.identification.min_markers
        refitted = associate_and_refit(rig, body, fit, blobs_left, blobs_right, free_left, free_right,
                                       self.config.smoother, self.marker_gate, row_offset, min_markers, refine)
        if refitted is not None:
            if refitted.association is None or refitted.observation is None:
                return None  # too little left to test a pose with
            assert refitted.observation.fit is not None  # the fitted observation carries its pose
            return self._scored(body, markers, chosen, refitted.observation, refitted.association,
                                refitted.observation.fit)
        association = None
        for _ in range(2):  # associate at the fit, refit with what that finds, once more if it changed
            frame = associate_and_observe(rig, body, fit.R, fit.t, fit.covariance, blobs_left, blobs_right,
                                          free_left, free_right, self.config.smoother, self.marker_gate, row_offset,
                                          min_markers, "identified", with_residuals=False)
            found = frame.association
            assert found is not None  # asked for (with_association)
            if association is not None and np.array_equal(found.blob_left, association.blob_left) and np.array_equal(
                    found.blob_right, association.blob_right):
                break
            association = found
            if too_little_to_fit(association.blob_left, association.blob_right, min_markers):
                return None
            assert frame.observation is not None  # markers were seen
            observation = frame.observation
            fit = fit_observation(rig, observation, fit.R, fit.t, refine, local=True)
        assert association is not None
        return self._scored(body, markers, chosen, replace(observation, fit=fit), association, fit)

    def _scored(self, body: BodyModel, markers: np.ndarray, chosen: np.ndarray, observation: BodyObservation,
                association: Association, fit: PoseFit) -> Hypothesis:
        passed = fit.chi2 <= self._test_level(fit.dof)
        score = association.truncated_chi2(self.marker_gate)
        return Hypothesis(body, markers, chosen, observation, association, fit.chi2, fit.dof, score, passed)

    # -- the decision -----------------------------------------------------------
    def _decide(self, bodies: Sequence[BodyModel], hypotheses: list[Hypothesis], free_left: np.ndarray,
                free_right: np.ndarray) -> Identification:
        margin = self.config.identification.ambiguity_chi2
        accepted: list[BodyObservation] = []
        ambiguous: list[str] = []
        used: set[tuple[str, int]] = set()
        remaining = {b.name for b in bodies}
        while remaining:
            best_per_body: dict[str, tuple[Hypothesis, Hypothesis | None]] = {}
            for name in remaining:
                options = sorted((h for h in hypotheses if h.body.name == name and h.passed
                                  and not (h.detections() & used)), key=lambda h: h.score)
                if not options:
                    continue
                best = options[0]
                rival = next((h for h in options[1:] if best.conflicts(h)), None)
                best_per_body[name] = (best, rival)
            if not best_per_body:
                break
            # the best fit per claimed detection goes first: a body that explains its detections well
            name, (best, rival) = min(best_per_body.items(), key=lambda item: item[1][0].score / max(
                2 * len(item[1][0].body), 1))
            remaining.discard(name)
            if rival is not None and rival.score - best.score < margin:
                ambiguous.append(name)
                continue
            near = next((h for h in hypotheses if h is not best and h.body is best.body and h.passed
                         and h.claims() == best.claims() and h.score - best.score < margin), None)
            accepted.append(best.observation if near is None else _with_nearby_minimum(best, near))
            used |= best.detections()
        return Identification(accepted, hypotheses, ambiguous)

    # -- the paper's way: distances only ------------------------------------------
    def _by_distances(self, bodies: Sequence[BodyModel], blobs_left: Blobs, blobs_right: Blobs, points: MarkerPoints,
                      row_offset: RowOffsetModel | None, free_left: np.ndarray,
                      free_right: np.ndarray) -> Identification:
        """Each body's most consistent distance assignment, as the paper's longest-edge search generalises."""
        ident = self.config.identification
        usable = free_left[points.left_index] & free_right[points.right_index] if len(points) else np.zeros(0, bool)
        keep = np.flatnonzero(usable)
        covariance = points.covariance[keep] if points.covariance is not None else None
        accepted = []
        for match in identify_bodies(bodies, points.points[keep], ident.distance_tolerance, ident.min_markers,
                                     covariance, ident.distance_sigmas):
            chosen = keep[match.point_index]
            R, t = kabsch(match.body.markers[match.marker_index], points.points[chosen])
            observation = observe(self.rig, match.body, match.marker_index, blobs_left, blobs_right,
                                  points.left_index[chosen], points.right_index[chosen],
                                  marker_corrections(self.rig, match.body, R, t, row_offset), self.pixel_sigma,
                                  "identified")
            fit = fit_observation(self.rig, observation, R, t, self.config.pose.refine)
            accepted.append(replace(observation, fit=fit))
        return Identification(accepted, [], [])
