"""A body at a known pose (with its uncertainty) → which detections are its markers.

Tracking by prediction: while a body is tracked, its predicted pose says where
each marker's image must be, and how sure that is. Each marker m is projected
into each camera (as the detector would see it: image centroid, the right
camera's learned row offset), and a detection j is a candidate for it when the
Mahalanobis distance of their difference ``e`` is inside a chi-square gate::

    d^2 = e^T (J_m C J_m^T + sigma_j^2 I)^-1 e <= gate,

with ``C`` the pose covariance (the contract's 6x6) and ``J_m`` the Jacobian of
the marker's pixels with respect to it. Markers and detections are then paired
one to one, per camera, by global assignment on ``d^2``
(``scipy.optimize.linear_sum_assignment``). No triangulation is needed: a
marker one camera sees is as useful as a stereo pair, and three markers in
total are enough to keep a track.

The same association serves identification, at each hypothesis's fitted pose.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np
from scipy.optimize import linear_sum_assignment

from mmtrack import camera_kernels
from mmtrack.bodies import BodyModel
from mmtrack.config import SmootherConfig
from mmtrack.detect import Blobs
from mmtrack.marker_image import OUTLINE_POINTS
from mmtrack.match import LinearRowOffset
from mmtrack.observation import (
    NO_ROW_OFFSET,
    BodyObservation,
    MarkerCorrections,
    RowOffsetModel,
    compiled_marker_images,
    gather_detections,
    marker_corrections,
    model_sigma_px,
    observe,
)
from mmtrack.pose import MAX_ITERATIONS, PoseFit, StereoObservations, project_body, residuals_and_jacobian
from mmtrack.records import fast_init
from mmtrack.rig import StereoRig
from mmtrack.small_linalg import sandwich, spd_solve

#: cost given to a marker-detection pair outside the gate
_OUTSIDE = 1e9


@fast_init
@dataclass(frozen=True)
class Association:
    """Which detection each of a body's markers is, per camera.

    Attributes:
        blob_left, blob_right: (M,) detection index per marker, -1 where none is in its gate.
        distance_left, distance_right: (M,) Mahalanobis d^2 of each pairing (inf where none).
        in_view_left, in_view_right: (M,) whether the marker's image is predicted inside that image
            and, for a disc, facing that camera.
        corrections: every marker's centroid shifts and row offset at the pose associated at.
    """

    blob_left: np.ndarray
    blob_right: np.ndarray
    distance_left: np.ndarray
    distance_right: np.ndarray
    in_view_left: np.ndarray
    in_view_right: np.ndarray
    corrections: MarkerCorrections

    @cached_property
    def count(self) -> int:
        """Detections claimed, both cameras (kept: the gate, the test and the score each ask)."""
        return int(np.count_nonzero(self.blob_left >= 0) + np.count_nonzero(self.blob_right >= 0))

    def truncated_chi2(self, gate: float) -> float:
        """Sum over every marker in view of ``min(d^2, gate)``, ``gate`` for a missed one.

        Comparable between hypotheses of one body whatever each claims: all are
        scored on the same markers.
        """
        total = 0.0
        for distance, in_view in ((self.distance_left, self.in_view_left), (self.distance_right, self.in_view_right)):
            total += float(np.minimum(distance[in_view], gate).sum())
        return total


def predicted_pixels(rig: StereoRig, body: BodyModel, R: np.ndarray, t: np.ndarray,
                     corrections: MarkerCorrections) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per camera: where the detector should see each marker (M, 2), the Jacobian (M, 2, 6), and in-view (M,)."""
    projected = project_body(rig, body.markers, R, t)
    points_left = body.markers @ R.T + t
    normal_left = R @ np.asarray(body.normal)
    width, height = rig.image_size
    out = {}
    for side, shift, points, normal in (("left", corrections.shift_left, points_left, normal_left),
                                        ("right", corrections.shift_right, rig.to_right_frame(points_left),
                                         rig.R @ normal_left)):
        uv, J = projected[side]
        uv = uv + shift
        if side == "right" and np.abs(corrections.row_offset).max(initial=0.0) > 1e-6:
            uv = rig.shift_rectified_rows(uv, -corrections.row_offset, "right")
        in_view = (points[:, 2] > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= width - 0.5) & (uv[:, 1] >= -0.5) & (
            uv[:, 1] <= height - 0.5)
        if body.marker_type == "disc":
            in_view &= points @ normal < 0  # the disc faces this camera
        out[side] = (uv, J, in_view)
    return out


@numba.njit(cache=True, nogil=True)
def _gated_distances(predicted, J, in_view, covariance, uv, sigmas, free, gate):
    """Mahalanobis d^2 of every marker and free detection, the assignment's cost (``_OUTSIDE`` past the gate),
    the free detections' indices, whether the gate leaves any choice, and the assignment where it leaves none:
    each marker's detection (-1: none) and d^2 (inf).

    No choice (each marker with at most one detection in its gate, each detection in at most one marker's)
    is the usual case, and its assignment is the in-gate pairs themselves. Compiled: it runs for every
    tracked body, camera and frame, on a handful of markers, where numpy's per-call overhead is the whole cost.
    """
    markers = predicted.shape[0]
    candidates = np.flatnonzero(free)
    detections = candidates.shape[0]
    d2 = np.empty((markers, detections))
    cost = np.empty((markers, detections))
    per_detection = np.zeros(detections, np.int64)
    choice = False
    for m in range(markers):
        # the pose's share of the innovation covariance, J C J^T (2 x 2)
        pose_share = sandwich(J[m], covariance)
        p00, p01, p11 = pose_share[0, 0], pose_share[0, 1], pose_share[1, 1]
        inside = 0
        for n in range(detections):
            j = candidates[n]
            variance = sigmas[j] * sigmas[j]
            a, b, d = p00 + variance, p01, p11 + variance
            ex, ey = uv[j, 0] - predicted[m, 0], uv[j, 1] - predicted[m, 1]
            distance = (d * ex * ex - 2.0 * b * ex * ey + a * ey * ey) / (a * d - b * b)
            d2[m, n] = distance
            if distance <= gate and in_view[m]:
                cost[m, n] = distance
                inside += 1
                per_detection[n] += 1
            else:
                cost[m, n] = _OUTSIDE
        choice = choice or inside > 1
    for n in range(detections):
        choice = choice or per_detection[n] > 1
    blob = np.full(markers, -1, np.int64)
    distance = np.full(markers, np.inf)
    if not choice:
        for m in range(markers):
            for n in range(detections):
                if cost[m, n] < _OUTSIDE:
                    blob[m], distance[m] = candidates[n], d2[m, n]
    return d2, cost, candidates, choice, blob, distance


def _assign(predicted: np.ndarray, J: np.ndarray, in_view: np.ndarray, covariance: np.ndarray, blobs: Blobs,
            free: np.ndarray, sigmas: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray]:
    """Global one-to-one assignment of markers to free detections of one camera inside the gate."""
    if not free.any() or not in_view.any():
        return np.full(len(predicted), -1), np.full(len(predicted), np.inf)
    d2, cost, candidates, choice, blob, distance = _gated_distances(predicted, J, in_view, covariance, blobs.uv,
                                                                    sigmas, free, float(gate))
    if choice:
        rows, cols = linear_sum_assignment(cost)
        keep = cost[rows, cols] < _OUTSIDE
        blob[rows[keep]] = candidates[cols[keep]]
        distance[rows[keep]] = d2[rows[keep], cols[keep]]
    return blob, distance


def associate(rig: StereoRig, body: BodyModel, R: np.ndarray, t: np.ndarray, covariance: np.ndarray,
              blobs_left: Blobs, blobs_right: Blobs, free_left: np.ndarray, free_right: np.ndarray,
              pixel_sigma: Callable[[np.ndarray], np.ndarray], gate: float,
              row_offset: RowOffsetModel | None = None) -> Association:
    """Pair the body's markers with the free detections of each camera (see the module docstring)."""
    compiled = compiled_marker_images(rig, body, R, t, row_offset)
    if compiled is not None:
        corrections, (left, right) = compiled
    else:
        corrections = marker_corrections(rig, body, R, t, row_offset)
        predicted = predicted_pixels(rig, body, R, t, corrections)
        left, right = predicted["left"], predicted["right"]
    blob_left, distance_left = _assign(*left, covariance, blobs_left, free_left, pixel_sigma(blobs_left.sigma), gate)
    blob_right, distance_right = _assign(*right, covariance, blobs_right, free_right, pixel_sigma(blobs_right.sigma),
                                         gate)
    return Association(blob_left, blob_right, distance_left, distance_right, left[2], right[2], corrections)


def associated_observation(rig: StereoRig, body: BodyModel, association: Association, blobs_left: Blobs,
                           blobs_right: Blobs, pixel_sigma: Callable[[np.ndarray], np.ndarray],
                           source: str) -> BodyObservation:
    """The observation of every marker the association found in at least one camera."""
    seen = (association.blob_left >= 0) | (association.blob_right >= 0)
    markers = np.flatnonzero(seen)
    return observe(rig, body, markers, blobs_left, blobs_right, association.blob_left[markers],
                   association.blob_right[markers], association.corrections, pixel_sigma, source)


@fast_init
@dataclass(frozen=True)
class AssociatedFrame:
    """A body's frame as :func:`associate_and_observe` assembles it.

    Attributes:
        association: which detection each marker is, per camera (:func:`associate`); None where the caller
            did not ask for it (``with_association``).
        observation: every marker associated in at least one camera (:func:`associated_observation`),
            its centres already computed; None where none was.
        enough: at least ``min_markers`` markers and four detections were associated (what a track
            needs to be followed); only then, and if asked for, are ``residuals`` and ``jacobian`` computed:
            the observation's sigma-whitened residuals at the pose associated at and their Jacobian
            (:func:`mmtrack.pose.residuals_and_jacobian`), else empty.
        claimed: the detections associated, both cameras (``Association.count``).
        innovation, largest_residual: with the residuals, their :func:`innovation_terms` under the covariance
            associated with; inf without them.
    """

    association: Association | None
    observation: BodyObservation | None
    enough: bool
    residuals: np.ndarray
    jacobian: np.ndarray
    claimed: int
    innovation: float = np.inf
    largest_residual: float = np.inf


def associate_and_observe(rig: StereoRig, body: BodyModel, R: np.ndarray, t: np.ndarray, covariance: np.ndarray,
                          blobs_left: Blobs, blobs_right: Blobs, free_left: np.ndarray, free_right: np.ndarray,
                          settings: SmootherConfig, gate: float, row_offset: RowOffsetModel | None, min_markers: int,
                          source: str, with_residuals: bool = True,
                          with_association: bool = True) -> AssociatedFrame:
    """:func:`associate` at (R, t), :func:`associated_observation` of what it finds, and the observation's
    residuals there, with the measurement sigmas of ``settings.pixel_sigma``.

    One compiled call (:func:`_compiled_frame`) where it applies, the same numbers bit for bit as the calls
    it stands for, whose dozen kernel and numpy steps were most of a followed frame's association (0.20 ms
    a body against 0.13, per call on the bench's frames); those calls where it does not. A caller that only
    needs the observation (a followed body) leaves out the association (``with_association=False``): its
    nine per-marker arrays are then not brought back from the compiled call.
    """
    compiled = _compiled_frame(rig, body, R, t, covariance, blobs_left, blobs_right, free_left, free_right,
                               settings.pixel_sigma_scale, settings.pixel_sigma_floor, gate, row_offset, min_markers,
                               source, with_residuals, with_association)
    if compiled is not None:
        return compiled
    association = associate(rig, body, R, t, covariance, blobs_left, blobs_right, free_left, free_right,
                            settings.pixel_sigma, gate, row_offset)
    seen = int(np.count_nonzero((association.blob_left >= 0) | (association.blob_right >= 0)))
    observation = (associated_observation(rig, body, association, blobs_left, blobs_right, settings.pixel_sigma,
                                          source) if seen else None)
    enough = seen >= min_markers and association.count >= 4
    residuals, jacobian = np.zeros(0), np.zeros((0, 6))
    if enough and with_residuals:
        assert observation is not None
        residuals, jacobian = residuals_and_jacobian(rig, observation.centres(rig), R, t)
    jacobian = np.ascontiguousarray(jacobian)
    innovation, largest = innovation_terms(residuals, jacobian, np.ascontiguousarray(covariance, dtype=np.float64))
    return AssociatedFrame(association if with_association else None, observation, enough, residuals, jacobian,
                           association.count, innovation, largest)


def _compiled_frame(rig: StereoRig, body: BodyModel, R: np.ndarray, t: np.ndarray, covariance: np.ndarray,
                    blobs_left: Blobs, blobs_right: Blobs, free_left: np.ndarray, free_right: np.ndarray,
                    sigma_scale: float, sigma_floor: float, gate: float, row_offset: RowOffsetModel | None,
                    min_markers: int, source: str, with_residuals: bool,
                    with_association: bool = True) -> AssociatedFrame | None:
    """:func:`associate_and_observe` in one compiled call (:func:`_associate_and_observe`, or
    :func:`_observe_associated` without the association), for measurement sigmas ``hypot(scale sigma, floor)``;
    None where that call does not apply: a lens or row-offset model the kernels lack, or a gate that leaves
    some marker a choice of detections (scipy's assignment decides there).
    """
    kernel_rig = rig.kernel_stereo
    if kernel_rig is None or not (row_offset is None or isinstance(row_offset, LinearRowOffset)):
        return None
    width, height = rig.image_size
    coefficients = NO_ROW_OFFSET if row_offset is None else np.asarray(row_offset.coefficients, dtype=np.float64)
    R = np.ascontiguousarray(R, dtype=np.float64)
    t = np.ascontiguousarray(t, dtype=np.float64).reshape(3)
    model_sigma = None if body.marker_sigma is None else model_sigma_px(rig, body, body.markers @ R.T + t)
    covariance = np.ascontiguousarray(covariance, dtype=np.float64)
    arguments = (*kernel_rig, body.kernel_markers, body.kernel_normal, R, t, float(body.marker_diameter / 2),
                 body.marker_type == "sphere", body.marker_type == "disc", OUTLINE_POINTS, coefficients, float(width),
                 float(height), covariance, blobs_left.uv, blobs_left.sigma,
                 free_left, blobs_right.uv, blobs_right.sigma, free_right, float(sigma_scale), float(sigma_floor),
                 float(gate), _NO_MODEL_SIGMA if model_sigma is None else model_sigma, int(min_markers),
                 bool(with_residuals))
    association = None
    if with_association:
        (choice, association_arrays, markers, blob_left, blob_right, uv_left, uv_right, sigma_left, sigma_right,
         centre_left, centre_right, residuals, jacobian, enough) = _associate_and_observe(*arguments)
        if choice:
            return None
        (blob_left_all, blob_right_all, distance_left, distance_right, in_view_left, in_view_right, shift_left_all,
         shift_right_all, offsets_all) = association_arrays
        corrections = MarkerCorrections(shift_left_all, shift_right_all, offsets_all, model_sigma)
        association = Association(blob_left_all, blob_right_all, distance_left, distance_right, in_view_left,
                                  in_view_right, corrections)
        claimed = association.count
        shift_left, shift_right, offsets = shift_left_all[markers], shift_right_all[markers], offsets_all[markers]
        model = body.markers[markers]
        innovation, largest = innovation_terms(residuals, jacobian, covariance)
    else:
        (choice, claimed, markers, blob_left, blob_right, uv_left, uv_right, sigma_left, sigma_right, centre_left,
         centre_right, residuals, jacobian, enough, shift_left, shift_right, offsets, model, innovation,
         largest) = _observe_associated(*arguments)
        if choice:
            return None
    if len(markers) == 0:
        return AssociatedFrame(association, None, enough, residuals, jacobian, claimed, innovation, largest)
    observation = BodyObservation(body, markers, StereoObservations(model, uv_left, uv_right, sigma_left, sigma_right),
                                  blob_left, blob_right, shift_left, shift_right, offsets, None, source)
    centres = StereoObservations(model, centre_left, centre_right, sigma_left, sigma_right)
    object.__setattr__(observation, "_cached_centres", (rig, centres))  # as BodyObservation.centres keeps them
    return AssociatedFrame(association, observation, enough, residuals, jacobian, claimed, innovation, largest)


_NO_MODEL_SIGMA = np.zeros(0)


@fast_init
@dataclass(frozen=True)
class Refitted:
    """What :func:`associate_and_refit` ends with: the association and its observation, whose ``fit`` is the
    pose fitted to it; both None where too little was associated to test a pose with."""

    association: Association | None
    observation: BodyObservation | None


def associate_and_refit(rig: StereoRig, body: BodyModel, start: PoseFit, blobs_left: Blobs, blobs_right: Blobs,
                        free_left: np.ndarray, free_right: np.ndarray, settings: SmootherConfig, gate: float,
                        row_offset: RowOffsetModel | None, min_markers: int, refine: bool) -> Refitted | None:
    """Identification's refinement of one pose hypothesis in one compiled call: associate every marker at
    ``start`` (its covariance gating), fit the pose to what is found (Gauss-Newton from there, staying in that
    minimum; Arun's start only without ``refine``), associate again at the fit, and refit once more if that
    found other detections.

    The same numbers bit for bit as :func:`associate_and_observe` and :func:`mmtrack.pose.gauss_newton` in
    that loop, whose Python between the calls was half a hypothesis's cost. None where it does not apply (a
    lens or row-offset model the kernels lack, marker sigmas in the body file, or a gate that leaves some
    marker a choice of detections): the caller runs that loop itself.
    """
    kernel_rig = rig.kernel_stereo
    if kernel_rig is None or body.marker_sigma is not None or not (
            row_offset is None or isinstance(row_offset, LinearRowOffset)):
        return None
    width, height = rig.image_size
    coefficients = NO_ROW_OFFSET if row_offset is None else np.asarray(row_offset.coefficients, dtype=np.float64)
    status, frame, R, t, covariance, chi2, rows, rms = _associate_and_refit(
        *kernel_rig, body.kernel_markers, body.kernel_normal, np.ascontiguousarray(start.R, dtype=np.float64),
        np.ascontiguousarray(start.t, dtype=np.float64).reshape(3), float(body.marker_diameter / 2),
        body.marker_type == "sphere", body.marker_type == "disc", OUTLINE_POINTS, coefficients, float(width),
        float(height), np.ascontiguousarray(start.covariance, dtype=np.float64), blobs_left.uv, blobs_left.sigma,
        free_left, blobs_right.uv, blobs_right.sigma, free_right, float(settings.pixel_sigma_scale),
        float(settings.pixel_sigma_floor), float(gate), _NO_MODEL_SIGMA, int(min_markers),
        MAX_ITERATIONS if refine else 0)
    if status == _GATE_LEFT_A_CHOICE:
        return None
    if status == _TOO_LITTLE:
        return Refitted(None, None)
    (_, association_arrays, markers, blob_left, blob_right, uv_left, uv_right, sigma_left, sigma_right, _, _, _, _,
     _) = frame
    (blob_left_all, blob_right_all, distance_left, distance_right, in_view_left, in_view_right, shift_left_all,
     shift_right_all, offsets_all) = association_arrays
    association = Association(blob_left_all, blob_right_all, distance_left, distance_right, in_view_left,
                              in_view_right, MarkerCorrections(shift_left_all, shift_right_all, offsets_all, None))
    fit = PoseFit(R, t, covariance, float(chi2), int(rows) - 6, float(rms))
    observation = BodyObservation(body, markers, StereoObservations(body.markers[markers], uv_left, uv_right,
                                                                    sigma_left, sigma_right),
                                  blob_left, blob_right, shift_left_all[markers], shift_right_all[markers],
                                  offsets_all[markers], fit, "identified")
    return Refitted(association, observation)


_FITTED, _TOO_LITTLE, _GATE_LEFT_A_CHOICE = 0, 1, 2


@numba.njit(cache=True, nogil=True)
def too_little_to_fit(blob_left: np.ndarray, blob_right: np.ndarray, min_markers: int) -> bool:
    """Whether an association leaves too little to test a pose with: fewer than ``min_markers`` markers seen, or
    no more detections than markers (a pose needs two cameras' view of at least one)."""
    seen, claimed = 0, 0
    for m in range(blob_left.shape[0]):
        left, right = blob_left[m] >= 0, blob_right[m] >= 0
        seen += left or right
        claimed += left + right
    return seen < min_markers or claimed < seen + 1


@numba.njit(cache=True, nogil=True)
def _associate_and_refit(K_left, D_left, K_right, D_right, R_rig, T_rig, M_left, M_right, M_right_inverse, model,
                         normal, R, t, radius, sphere, disc, count, row_coefficients, width, height, covariance,
                         uv_left_all, sigma_left_all, free_left, uv_right_all, sigma_right_all, free_right,
                         sigma_scale, sigma_floor, gate, model_sigma, min_markers, iterations):
    """:func:`associate_and_refit`'s loop: (status, the association's frame as :func:`_associate_and_observe`
    returns it, and the fit's R, t, covariance, chi2, rows and RMS)."""
    first = _associate_and_observe(K_left, D_left, K_right, D_right, R_rig, T_rig, M_left, M_right, M_right_inverse,
                                   model, normal, R, t, radius, sphere, disc, count, row_coefficients, width, height,
                                   covariance, uv_left_all, sigma_left_all, free_left, uv_right_all, sigma_right_all,
                                   free_right, sigma_scale, sigma_floor, gate, model_sigma, min_markers, False)
    if first[0]:
        return _GATE_LEFT_A_CHOICE, first, R, t, covariance, 0.0, 0, 0.0
    if too_little_to_fit(first[1][0], first[1][1], min_markers):
        return _TOO_LITTLE, first, R, t, covariance, 0.0, 0, 0.0
    R1, t1, covariance1, chi2_1, rows1, rms1 = camera_kernels.gauss_newton(
        K_left, D_left, K_right, D_right, R_rig, T_rig, model[first[2]], R, t.copy(), first[9], first[10], first[7],
        first[8], iterations, 0.0)
    second = _associate_and_observe(K_left, D_left, K_right, D_right, R_rig, T_rig, M_left, M_right, M_right_inverse,
                                    model, normal, R1, t1, radius, sphere, disc, count, row_coefficients, width,
                                    height, covariance1, uv_left_all, sigma_left_all, free_left, uv_right_all,
                                    sigma_right_all, free_right, sigma_scale, sigma_floor, gate, model_sigma,
                                    min_markers, False)
    if second[0]:
        return _GATE_LEFT_A_CHOICE, second, R1, t1, covariance1, 0.0, 0, 0.0
    if np.array_equal(second[1][0], first[1][0]) and np.array_equal(second[1][1], first[1][1]):
        return _FITTED, first, R1, t1, covariance1, chi2_1, rows1, rms1
    if too_little_to_fit(second[1][0], second[1][1], min_markers):
        return _TOO_LITTLE, second, R1, t1, covariance1, 0.0, 0, 0.0
    R2, t2, covariance2, chi2_2, rows2, rms2 = camera_kernels.gauss_newton(
        K_left, D_left, K_right, D_right, R_rig, T_rig, model[second[2]], R1, t1.copy(), second[9], second[10],
        second[7], second[8], iterations, 0.0)
    return _FITTED, second, R2, t2, covariance2, chi2_2, rows2, rms2


@numba.njit(cache=True, nogil=True)
def innovation_chi2(r: np.ndarray, J: np.ndarray, covariance: np.ndarray) -> float:
    """``r^T (J C J^T + I)^-1 r`` for whitened residuals r with Jacobian J at a pose of covariance C: the
    innovation's chi-square. Compiled: numpy's overhead on a 16x16 system was most of a gate's cost. S is at
    least the identity: positive definite and well conditioned."""
    S = sandwich(J, covariance)
    for i in range(len(r)):
        S[i, i] += 1.0
    return float(r @ spd_solve(S, r))


@numba.njit(cache=True, nogil=True)
def innovation_terms(r: np.ndarray, J: np.ndarray, covariance: np.ndarray) -> tuple[float, float]:
    """(:func:`innovation_chi2`, largest |r|): what a gate asks of residuals at a prediction; (inf, inf) for none."""
    if r.shape[0] == 0:
        return np.inf, np.inf
    return innovation_chi2(r, J, covariance), np.abs(r).max()


@numba.njit(cache=True, nogil=True)
def _observe_associated(K_left, D_left, K_right, D_right, R_rig, T_rig, M_left, M_right, M_right_inverse, model,
                        normal, R, t, radius, sphere, disc, count, row_coefficients, width, height, covariance,
                        uv_left_all, sigma_left_all, free_left, uv_right_all, sigma_right_all, free_right,
                        sigma_scale, sigma_floor, gate, model_sigma, min_markers, with_residuals):
    """:func:`_associate_and_observe` without its association: (choice, detections claimed, the observation's
    arrays, residuals, Jacobian, enough, the seen markers' shifts, row offsets and body-frame positions, and the
    residuals' :func:`innovation_chi2` under the covariance and largest magnitude, inf without residuals).

    What a followed body needs: each array brought back from a compiled call to Python costs ~0.5 us, and the
    association's nine (with the Python-side selection of the seen markers' rows) were a tenth of a follow.
    """
    (choice, association, markers, blob_left, blob_right, uv_left, uv_right, sigma_left, sigma_right, centre_left,
     centre_right, residuals, jacobian, enough) = _associate_and_observe(
        K_left, D_left, K_right, D_right, R_rig, T_rig, M_left, M_right, M_right_inverse, model, normal, R, t,
        radius, sphere, disc, count, row_coefficients, width, height, covariance, uv_left_all, sigma_left_all,
        free_left, uv_right_all, sigma_right_all, free_right, sigma_scale, sigma_floor, gate, model_sigma,
        min_markers, with_residuals)
    blob_left_all, blob_right_all = association[0], association[1]
    claimed = 0
    for m in range(blob_left_all.shape[0]):
        claimed += (blob_left_all[m] >= 0) + (blob_right_all[m] >= 0)
    innovation, largest = innovation_terms(residuals, jacobian, covariance)
    return (choice, claimed, markers, blob_left, blob_right, uv_left, uv_right, sigma_left, sigma_right, centre_left,
            centre_right, residuals, jacobian, enough, association[6][markers], association[7][markers],
            association[8][markers], model[markers], innovation, largest)


@numba.njit(cache=True, nogil=True)
def _measurement_sigmas(sigma: np.ndarray, scale: float, floor: float) -> np.ndarray:
    """``SmootherConfig.pixel_sigma``: ``hypot(scale sigma, floor)`` (numpy's hypot is the C library's too)."""
    out = np.empty(sigma.shape[0])
    for i in range(sigma.shape[0]):
        out[i] = math.hypot(sigma[i] * scale, floor)
    return out


@numba.njit(cache=True, nogil=True)
def _associate_and_observe(K_left, D_left, K_right, D_right, R_rig, T_rig, M_left, M_right, M_right_inverse, model,
                           normal, R, t, radius, sphere, disc, count, row_coefficients, width, height, covariance,
                           uv_left_all, sigma_left_all, free_left, uv_right_all, sigma_right_all, free_right,
                           sigma_scale, sigma_floor, gate, model_sigma, min_markers, with_residuals):
    """The general path's steps, in its order and with its kernels: the markers' predicted images, each camera's
    gated distances, the observation's gathered detections and sigmas, its centres (shifts off, the right rows
    moved back) and their whitened residuals at (R, t). Returns a flag first: the gate left a choice, and the
    rest is not computed. Then the association's per-marker arrays (detection, d^2, in view per camera; shifts
    and row offsets), the observation's (markers seen, their detections, pixels, sigmas, centres), the
    residuals and Jacobian, and whether there was enough to follow."""
    (shift_left_all, shift_right_all, offsets_all, predicted_left, J_left, in_view_left, predicted_right, J_right,
     in_view_right) = camera_kernels.predicted_marker_images(K_left, D_left, K_right, D_right, R_rig, T_rig, M_left,
                                                             M_right, M_right_inverse, model, normal, R, t, radius,
                                                             sphere, disc, count, row_coefficients, width, height)
    n = model.shape[0]
    sigmas_left = _measurement_sigmas(sigma_left_all, sigma_scale, sigma_floor)
    sigmas_right = _measurement_sigmas(sigma_right_all, sigma_scale, sigma_floor)
    blob_left_all = np.full(n, -1, np.int64)
    blob_right_all = np.full(n, -1, np.int64)
    distance_left = np.full(n, np.inf)
    distance_right = np.full(n, np.inf)
    for side in range(2):
        predicted, J, in_view, uv, sigmas, free = (
            (predicted_left, J_left, in_view_left, uv_left_all, sigmas_left, free_left) if side == 0 else
            (predicted_right, J_right, in_view_right, uv_right_all, sigmas_right, free_right))
        if not free.any() or not in_view.any():
            continue
        _, _, _, choice, blob, distance = _gated_distances(predicted, J, in_view, covariance, uv, sigmas, free, gate)
        if choice:
            empty2, empty1, none = np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64)
            return (True, (none, none, empty1, empty1, np.zeros(0, np.bool_), np.zeros(0, np.bool_), empty2, empty2,
                           empty1), none, none, none, empty2, empty2, empty1, empty1, empty2, empty2, empty1,
                    np.zeros((0, 6)), False)
        if side == 0:
            blob_left_all, distance_left = blob, distance
        else:
            blob_right_all, distance_right = blob, distance
    seen = 0
    claimed = 0
    for m in range(n):
        seen += blob_left_all[m] >= 0 or blob_right_all[m] >= 0
        claimed += (blob_left_all[m] >= 0) + (blob_right_all[m] >= 0)
    markers = np.empty(seen, np.int64)
    k = 0
    for m in range(n):
        if blob_left_all[m] >= 0 or blob_right_all[m] >= 0:
            markers[k] = m
            k += 1
    blob_left, blob_right = blob_left_all[markers], blob_right_all[markers]
    uv_left, sigma_left = gather_detections(blob_left, uv_left_all, sigma_left_all)
    uv_right, sigma_right = gather_detections(blob_right, uv_right_all, sigma_right_all)
    sigma_left = _measurement_sigmas(sigma_left, sigma_scale, sigma_floor)
    sigma_right = _measurement_sigmas(sigma_right, sigma_scale, sigma_floor)
    if model_sigma.shape[0]:
        for i in range(seen):
            sigma_left[i] = math.hypot(sigma_left[i], model_sigma[markers[i]])
            sigma_right[i] = math.hypot(sigma_right[i], model_sigma[markers[i]])
    shift_left, shift_right, offsets = shift_left_all[markers], shift_right_all[markers], offsets_all[markers]
    centre_right = uv_right.copy()
    right = np.flatnonzero(blob_right >= 0)
    if right.shape[0] and np.abs(offsets[right]).max() > 1e-6:
        centre_right[right] = camera_kernels.shift_rectified_rows(K_right, D_right, M_right, M_right_inverse,
                                                                  centre_right[right], offsets[right])
    centre_left = uv_left - shift_left
    centre_right = centre_right - shift_right
    enough = seen >= min_markers and claimed >= 4
    if enough and with_residuals:
        residuals, jacobian = camera_kernels.stereo_residuals(K_left, D_left, K_right, D_right, R_rig, T_rig,
                                                              model[markers], R, t, centre_left, centre_right,
                                                              sigma_left, sigma_right)
    else:
        residuals, jacobian = np.zeros(0), np.zeros((0, 6))
    association = (blob_left_all, blob_right_all, distance_left, distance_right, in_view_left, in_view_right,
                   shift_left_all, shift_right_all, offsets_all)
    return (False, association, markers, blob_left, blob_right, uv_left, uv_right, sigma_left, sigma_right,
            centre_left, centre_right, residuals, jacobian, enough)
