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

from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
from scipy.optimize import linear_sum_assignment

from mmtrack.bodies import BodyModel
from mmtrack.detect import Blobs
from mmtrack.observation import (
    BodyObservation,
    MarkerCorrections,
    RowOffsetModel,
    compiled_marker_images,
    marker_corrections,
    observe,
)
from mmtrack.pose import project_body
from mmtrack.rig import StereoRig

#: cost given to a marker-detection pair outside the gate
_OUTSIDE = 1e9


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

    @property
    def count(self) -> int:
        """Detections claimed, both cameras."""
        return int(np.sum(self.blob_left >= 0) + np.sum(self.blob_right >= 0))

    def truncated_chi2(self, gate: float) -> float:
        """Sum over every marker in view of ``min(d^2, gate)``, ``gate`` for a missed one.

        Comparable between hypotheses of one body whatever each claims: all are
        scored on the same markers.
        """
        total = 0.0
        for distance, in_view in ((self.distance_left, self.in_view_left), (self.distance_right, self.in_view_right)):
            total += float(np.sum(np.minimum(distance[in_view], gate)))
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
        JC = J[m] @ covariance
        p00 = JC[0] @ J[m, 0]
        p01 = JC[0] @ J[m, 1]
        p11 = JC[1] @ J[m, 1]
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
