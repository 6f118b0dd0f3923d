"""One stereo frame → marker measurements of every body (the front end).

frames → blobs (``detect``) → stereo pairs (``match``) → 3-D points
(``triangulate``) → bodies (``bodies.identify_bodies``) → per-frame pose
(``pose.fit_pose``, on request). Each arrow is a plain data type; this module only wires
them. After a body is identified from three or more stereo markers, its other
markers are looked for among the blobs left unmatched in each camera (a
marker only one camera sees still constrains the pose, as ray-based
commercial systems use it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mmtrack.bodies import BodyMatch, BodyModel, identify_bodies
from mmtrack.config import TrackerConfig
from mmtrack.detect import BlobDetector, Blobs
from mmtrack.match import StereoMatcher, StereoMatches
from mmtrack.pose import PoseFit, StereoObservations, fit_pose, gauss_newton, kabsch
from mmtrack.rig import StereoRig
from mmtrack.triangulate import MarkerPoints, triangulate_matches


@dataclass(frozen=True)
class BodyObservation:
    """One body's markers as seen in one frame, and the pose they give.

    Attributes:
        body: the body model.
        marker_index: (K,) which markers were seen (stereo first, then one-camera).
        observations: the detections of those markers (NaN in a camera that missed one).
        stereo_count: how many of the K were seen by both cameras (they come first).
        points: (stereo_count, 3) their triangulated positions, left frame.
        row_offset: (stereo_count,) the matcher's learned rectified-row offset of each stereo pair.
        initial_rotation, initial_translation: the Kabsch pose of the triangulated points.
        fit: the per-frame pose fitted to every detection (Gauss–Newton), or None
            when the pipeline was asked not to fit (the smoother fits in its graph).
    """

    body: BodyModel
    marker_index: np.ndarray
    observations: StereoObservations
    stereo_count: int
    points: np.ndarray
    row_offset: np.ndarray
    initial_rotation: np.ndarray
    initial_translation: np.ndarray
    fit: PoseFit | None


@dataclass(frozen=True)
class FrameMeasurement:
    """Everything the front end found in one stereo frame."""

    t: float
    blobs_left: Blobs
    blobs_right: Blobs
    matches: StereoMatches
    points: MarkerPoints
    identified: list[BodyMatch]
    bodies: list[BodyObservation]

    def body(self, name: str) -> BodyObservation | None:
        return next((b for b in self.bodies if b.body.name == name), None)


def _nearest_unmatched(projected: np.ndarray, blobs: Blobs, free: np.ndarray, gate: float) -> int | None:
    if not free.any():
        return None
    candidates = np.flatnonzero(free)
    distance = np.linalg.norm(blobs.uv[candidates] - projected, axis=1)
    best = int(np.argmin(distance))
    return int(candidates[best]) if distance[best] <= gate else None


class FramePipeline:
    """Configured once with the rig and bodies; ``process`` turns a stereo frame into measurements.

    ``fit_poses`` asks for each body's per-frame pose (Gauss–Newton on its
    detections); without it only the Kabsch pose is given, which is all a
    smoother that solves its own graph needs.
    """

    def __init__(self, rig: StereoRig, bodies: Sequence[BodyModel], config: TrackerConfig | None = None,
                 fit_poses: bool = True) -> None:
        self.rig = rig
        self.fit_poses = fit_poses
        self.bodies = list(bodies)
        self.config = config or TrackerConfig()
        self.detector_left = BlobDetector(self.config.detection)
        self.detector_right = BlobDetector(self.config.detection)
        self.matcher = StereoMatcher(rig, self.config.matching)

    def detect(self, left: np.ndarray, right: np.ndarray) -> tuple[Blobs, Blobs]:
        return self.detector_left.detect(left), self.detector_right.detect(right)

    def markers(self, left: np.ndarray, right: np.ndarray) -> tuple[Blobs, Blobs, StereoMatches, MarkerPoints]:
        """Detection, matching and triangulation: individual markers, no bodies."""
        blobs_left, blobs_right = self.detect(left, right)
        matches = self.matcher.match(blobs_left, blobs_right)
        points = triangulate_matches(self.rig, matches, self.config.triangulation.max_reprojection_px,
                                     blobs_left.sigma[matches.left_index], blobs_right.sigma[matches.right_index])
        return blobs_left, blobs_right, matches, points

    def process(self, left: np.ndarray, right: np.ndarray, t: float = 0.0) -> FrameMeasurement:
        blobs_left, blobs_right, matches, points = self.markers(left, right)
        ident = self.config.identification
        identified = identify_bodies(self.bodies, points.points, ident.distance_tolerance, ident.min_markers,
                                     points.covariance, ident.distance_sigmas)
        free_left = np.ones(len(blobs_left), dtype=bool)
        free_right = np.ones(len(blobs_right), dtype=bool)
        free_left[matches.left_index] = False
        free_right[matches.right_index] = False
        observed = [self._observe(found, points, blobs_left, blobs_right, free_left, free_right)
                    for found in identified]
        return FrameMeasurement(t, blobs_left, blobs_right, matches, points, identified, observed)

    def _observe(self, found: BodyMatch, points: MarkerPoints, blobs_left: Blobs, blobs_right: Blobs,
                 free_left: np.ndarray, free_right: np.ndarray) -> BodyObservation:
        body = found.body
        li, ri = points.left_index[found.point_index], points.right_index[found.point_index]
        markers = list(found.marker_index)
        uv_left, uv_right = list(blobs_left.uv[li]), list(blobs_right.uv[ri])
        sigma_left, sigma_right = list(blobs_left.sigma[li]), list(blobs_right.sigma[ri])
        stereo = StereoObservations(body.markers[found.marker_index], np.array(uv_left), np.array(uv_right),
                                    np.array(sigma_left), np.array(sigma_right))
        stereo_points = points.points[found.point_index]
        R0, t0 = kabsch(stereo.model, stereo_points)
        missing = [m for m in range(len(body)) if m not in markers]
        if missing:
            gate = self.config.identification.mono_gate_px
            predicted = body.markers[missing] @ R0.T + t0
            proj_left, proj_right = self.rig.project(predicted)
            nan2 = np.full(2, np.nan)
            for k, marker in enumerate(missing):
                hit_l = _nearest_unmatched(proj_left[k], blobs_left, free_left, gate)
                hit_r = _nearest_unmatched(proj_right[k], blobs_right, free_right, gate)
                if (hit_l is None) == (hit_r is None):
                    continue  # unseen, or seen by both yet unmatched (then not trusted as a pair)
                markers.append(marker)
                if hit_l is not None:
                    free_left[hit_l] = False
                    uv_left.append(blobs_left.uv[hit_l])
                    sigma_left.append(blobs_left.sigma[hit_l])
                    uv_right.append(nan2)
                    sigma_right.append(np.nan)
                else:
                    free_right[hit_r] = False
                    uv_left.append(nan2)
                    sigma_left.append(np.nan)
                    uv_right.append(blobs_right.uv[hit_r])
                    sigma_right.append(blobs_right.sigma[hit_r])
        stereo_count = len(found.marker_index)
        if len(markers) > stereo_count:
            observations = StereoObservations(body.markers[markers], np.array(uv_left), np.array(uv_right),
                                              np.array(sigma_left), np.array(sigma_right))
        else:
            observations = stereo
        if not self.fit_poses:
            fit = None
        elif self.config.pose.refine:
            fit = fit_pose(self.rig, observations, R0, t0)
        else:
            fit = gauss_newton(self.rig, observations, R0, t0, iterations=0)  # Arun's pose, its covariance
        return BodyObservation(body, np.array(markers), observations, stereo_count, stereo_points,
                               points.row_offset[found.point_index], R0, t0, fit)
