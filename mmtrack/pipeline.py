"""The per-frame front end: a stereo frame → detections → stereo pairs → 3-D points → identified bodies.

frames → blobs (``detect``) → stereo pairs (``match``) → 3-D points
(``triangulate``) → bodies (``identify``, every hypothesis tested on the
images, each body's per-frame pose with it). Each arrow is a plain data type;
this module only wires them. The tracking policy (``tracking.py``) calls the
stages one by one, skipping triangulation and identification while bodies
are followed by prediction; :meth:`FramePipeline.process` runs them all, as
per-frame tracking (``smoother: none``) does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mmtrack.bodies import BodyModel
from mmtrack.config import TrackerConfig
from mmtrack.detect import BlobDetector, Blobs
from mmtrack.identify import Identification, Identifier
from mmtrack.match import StereoMatcher, StereoMatches
from mmtrack.observation import BodyObservation, RowOffsetModel
from mmtrack.records import fast_init
from mmtrack.rig import StereoRig
from mmtrack.triangulate import MarkerPoints, triangulate_matches


@fast_init
@dataclass(frozen=True)
class FrameMeasurement:
    """What the front end found in one stereo frame.

    ``matches``, ``points`` and ``identification`` are None on frames where
    every body was followed by prediction and nothing needed triangulating.
    ``bodies`` are the observations the frame's estimates used.
    """

    t: float
    blobs_left: Blobs
    blobs_right: Blobs
    matches: StereoMatches | None
    points: MarkerPoints | None
    identification: Identification | None
    bodies: list[BodyObservation]

    def body(self, name: str) -> BodyObservation | None:
        return next((b for b in self.bodies if b.body.name == name), None)


class FramePipeline:
    """Configured once with the rig and bodies; its stages turn a stereo frame into measurements."""

    def __init__(self, rig: StereoRig, bodies: Sequence[BodyModel], config: TrackerConfig | None = None) -> None:
        self.rig = rig
        self.bodies = list(bodies)
        self.config = config or TrackerConfig()
        self.detector_left = BlobDetector(self.config.detection)
        self.detector_right = BlobDetector(self.config.detection)
        self.matcher = StereoMatcher(rig, self.config.matching)
        self.identifier = Identifier(rig, self.bodies, self.config)

    @property
    def row_offset(self) -> RowOffsetModel | None:
        """The right camera's residual row offset the epipolar matcher has learned (None for Algorithm 1)."""
        return self.matcher.epipolar.row_offset if self.config.matching.method == "epipolar" else None

    def detect(self, left: np.ndarray, right: np.ndarray) -> tuple[Blobs, Blobs]:
        return self.detector_left.detect(left), self.detector_right.detect(right)

    def stereo(self, blobs_left: Blobs, blobs_right: Blobs) -> tuple[StereoMatches, MarkerPoints]:
        """Matching and triangulation: individual markers, no bodies."""
        matches = self.matcher.match(blobs_left, blobs_right)
        points = triangulate_matches(self.rig, matches, self.config.triangulation.max_reprojection_px,
                                     blobs_left.sigma[matches.left_index], blobs_right.sigma[matches.right_index])
        return matches, points

    def markers(self, left: np.ndarray, right: np.ndarray) -> tuple[Blobs, Blobs, StereoMatches, MarkerPoints]:
        """Detection, matching and triangulation of one frame."""
        blobs_left, blobs_right = self.detect(left, right)
        return (blobs_left, blobs_right, *self.stereo(blobs_left, blobs_right))

    def process(self, left: np.ndarray, right: np.ndarray, t: float = 0.0) -> FrameMeasurement:
        """Every stage on one frame, every body identified afresh."""
        return self.process_detected(*self.detect(left, right), t)

    def process_detected(self, blobs_left: Blobs, blobs_right: Blobs, t: float = 0.0) -> FrameMeasurement:
        """:meth:`process` after detection."""
        matches, points = self.stereo(blobs_left, blobs_right)
        identification = self.identifier.identify(blobs_left, blobs_right, points, self.row_offset)
        return FrameMeasurement(t, blobs_left, blobs_right, matches, points, identification,
                                list(identification.accepted))
