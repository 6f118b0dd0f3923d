"""The AprilTag baseline: the reference AprilTag 3 detector, then our own pose from its corners.

The paper compares Mobile MoCap with AprilTags seen by an RGB camera on the same
rig. Detection uses the AprilTag library itself (``pupil-apriltags``). Its
built-in pose assumes an undistorted pinhole camera, which a 100-degree lens is
not, so the corners are undistorted with the camera's own model first, and the
pose is solved with OpenCV's IPPE for squares, which returns *both* solutions of
the planar ambiguity; the one with the smaller reprojection error is kept (the
other is reported too: when the two are close the pose is untrustworthy).

Tag frame (as the AprilTag library defines it): origin at the tag centre, x to
the right, y down, z into the tag, so a tag facing the camera has ``R = I``.
"""

from __future__ import annotations

import atexit
from dataclasses import dataclass
from functools import cache

import cv2
import numpy as np

from mmtrack.errors import need
from mmtrack.rig import Camera

need("pupil_apriltags", "eval", "the AprilTag baseline")
from pupil_apriltags import Detector  # noqa: E402 - after the one-line refusal when it is missing

#: where AprilTag puts the centre of pixel (0, 0); OpenCV puts it at 0
APRILTAG_PIXEL_CENTRE = 0.5


@cache
def shared_detector(family: str, threads: int, quad_decimate: float, refine_edges: bool) -> Detector:
    """One library detector per setting for the whole process.

    pupil-apriltags' ``Detector.__del__`` destroys the tag families before the detector that still holds
    their decode tables, which corrupts the heap now and then (seen in our test suite, and at the exit of
    a process holding several detectors: "corrupted size vs. prev_size", status 134). So detectors are
    built once, kept, and never destroyed: at exit they are disarmed, and the process's memory goes back
    to the system whole.
    """
    detector = Detector(families=family, nthreads=threads, quad_decimate=quad_decimate,
                        refine_edges=int(refine_edges))
    _built.append(detector)
    return detector


_built: list[Detector] = []


@atexit.register
def _disarm_detectors() -> None:
    for detector in _built:
        detector.tag_detector_ptr = None  # its __del__ then frees nothing


@dataclass(frozen=True)
class TagPose:
    """One detected tag and its pose in the camera frame (``p_camera = R p_tag + t``).

    Attributes:
        tag_id: the tag's id.
        corners: (4, 2) pixel corners as the library gives them: its order, its convention (pixel centres at +0.5).
        R, t: the better of the two IPPE solutions.
        reprojection_px: RMS corner reprojection error of that solution.
        alternative_px: the other solution's RMS error (close to ``reprojection_px``: ambiguous).
        decision_margin: the library's decoding confidence.
    """

    tag_id: int
    corners: np.ndarray
    R: np.ndarray
    t: np.ndarray
    reprojection_px: float
    alternative_px: float
    decision_margin: float


class AprilTagBaseline:
    """Detect tags and estimate their poses for one calibrated camera."""

    def __init__(self, camera: Camera, tag_size: float = 0.052, family: str = "tag36h11",
                 quad_decimate: float = 1.0, refine_edges: bool = True, threads: int = 1) -> None:
        self.camera = camera
        self.tag_size = float(tag_size)
        # full-resolution quads: small, far tags are exactly the paper's hard case
        self.detector = shared_detector(family, int(threads), float(quad_decimate), bool(refine_edges))
        half = self.tag_size / 2
        # the order IPPE_SQUARE requires; the library's corners, rolled by two, land on it with the tag frame
        # x right, y down, z into the tag (checked against the simulator's exact tag pose)
        self.object_points = np.array([[-half, half, 0.0], [half, half, 0.0], [half, -half, 0.0], [-half, -half, 0.0]])

    def detect(self, image: np.ndarray) -> list[TagPose]:
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        out = []
        for detection in self.detector.detect(np.ascontiguousarray(grey)):
            corners = np.asarray(detection.corners, dtype=np.float64)
            pose = self.solve(corners)
            if pose is None:
                continue
            R, t, error, alternative = pose
            out.append(TagPose(int(detection.tag_id), corners, R, t, error, alternative,
                               float(detection.decision_margin)))
        return out

    def solve(self, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float] | None:
        """Both IPPE solutions from the library's corners, undistorted; the better one first.

        AprilTag puts a pixel's centre at (0.5, 0.5), OpenCV at (0, 0) (confirmed by AprilTag's maintainers,
        AprilRobotics/apriltag#121; measured here: +0.48, +0.52 px on simulated tags): the corners are
        moved into OpenCV's convention before the camera model, which is OpenCV's, sees them.
        """
        opencv_corners = np.asarray(corners, dtype=np.float64) - APRILTAG_PIXEL_CENTRE
        ideal = self.camera.undistort(np.roll(opencv_corners, 2, axis=0))
        count, rvecs, tvecs, errors = cv2.solvePnPGeneric(
            self.object_points, ideal, self.camera.K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
        if count == 0:
            return None
        errors = np.asarray(errors).ravel()
        order = np.argsort(errors)
        best = order[0]
        R = cv2.Rodrigues(rvecs[best])[0]
        alternative = float(errors[order[1]]) if count > 1 else float("inf")
        return R, np.asarray(tvecs[best]).ravel(), float(errors[best]), alternative
