"""A viewer: every stage of a frame and every body's pose, logged to rerun (``mmtrack view``, ``track --view``).

Per frame, on the ``capture`` timeline (the frames' own times):

- ``left/image``, ``right/image``: the grey frames; ``.../threshold``: the pixels
  above the detector's threshold (the paper's Fig. 2, b); ``.../blobs``: each
  detection as a circle of its radius (c); ``.../centroids`` (d); and
  ``.../pairs``: the detections used for a marker, the same colour (class id) in
  both images for a stereo pair (e).
- ``world/markers``: the triangulated markers, in the left camera frame.
- ``world/bodies/<body>``: the pose (a transform; the body's markers hang
  under it), ``.../covariance``: the 3-sigma position ellipsoid, in camera axes,
  and ``world/trajectories/<body>``: the path so far (the last ``trail`` poses).

With a display the rerun viewer is started; without one (or with a file
name) the log is saved as an ``.rrd`` file, which ``rerun FILE.rrd`` opens.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from mmtrack.bodies import BodyModel
from mmtrack.detect import DetectorConfig, threshold_for, threshold_level, to_grey
from mmtrack.errors import MmtrackError
from mmtrack.estimate import PoseEstimate
from mmtrack.pipeline import FrameMeasurement

#: a 3-sigma ellipsoid holds 97 % of a 3-D Gaussian
ELLIPSOID_SIGMAS = 3.0


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _rerun():
    try:
        import rerun
    except ImportError:
        raise MmtrackError("the viewer needs rerun: pip install 'mmtrack[view]'") from None
    return rerun


def covariance_ellipsoid(covariance: np.ndarray, sigmas: float = ELLIPSOID_SIGMAS) -> tuple[np.ndarray, np.ndarray]:
    """Half sizes and orientation (xyzw) of the ``sigmas`` ellipsoid of a 3x3 covariance:
    its axes are the eigenvectors, its half sizes ``sigmas * sqrt(eigenvalues)``."""
    values, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T))
    if np.linalg.det(vectors) < 0:
        vectors[:, 0] = -vectors[:, 0]  # a rotation, not a reflection
    return sigmas * np.sqrt(np.clip(values, 0.0, None)), Rotation.from_matrix(vectors).as_quat()


class RerunViewer:
    def __init__(self, bodies: Sequence[BodyModel], detection: DetectorConfig, save: str | Path | None = None,
                 trail: int = 300) -> None:
        rr = self.rr = _rerun()
        self.detection = detection
        self.stream = rr.RecordingStream("mmtrack")
        self.path = None
        if save is None and has_display():
            self.stream.spawn()
        else:
            self.path = Path(save or "mmtrack.rrd")
            try:
                self.stream.save(self.path)
            except Exception as exc:  # rerun's own error for an unwritable path
                raise MmtrackError(f"{self.path}: cannot write the viewer's log: {exc}") from None
        self.trails: dict[str, deque[np.ndarray]] = {b.name: deque(maxlen=trail) for b in bodies}
        self.stream.log("world", rr.ViewCoordinates.RDF, static=True)  # OpenCV's camera frame: x right, y down
        for body in bodies:
            self.stream.log(f"world/bodies/{body.name}/markers",
                            rr.Points3D(body.markers, radii=0.5 * body.marker_diameter), static=True)

    def log(self, t: float, left: np.ndarray, right: np.ndarray, measurement: FrameMeasurement | None,
            estimates: Sequence[PoseEstimate]) -> None:
        rr, stream = self.rr, self.stream
        stream.set_time("capture", duration=float(t))
        blobs = (measurement.blobs_left, measurement.blobs_right) if measurement is not None else (None, None)
        for side, image, found in (("left", left, blobs[0]), ("right", right, blobs[1])):
            grey = to_grey(image, self.detection)
            # the threshold the detector used on this frame (its background and noise), not measured again
            level = (threshold_for(found.background, found.noise, self.detection) if found is not None
                     else threshold_level(grey, self.detection)[0])
            stream.log(f"{side}/image", rr.Image(grey))
            stream.log(f"{side}/threshold", rr.SegmentationImage((grey > level).astype(np.uint8)))
        if measurement is not None:
            self._log_detections(measurement)
        for e in estimates:
            color = [60, 200, 80] if e.valid else [200, 160, 60]  # coasting predictions in amber
            stream.log(f"world/bodies/{e.body}", rr.Transform3D(translation=e.position, quaternion=e.quaternion))
            half_sizes, orientation = covariance_ellipsoid(np.asarray(e.covariance)[:3, :3])
            stream.log(f"world/covariance/{e.body}", rr.Ellipsoids3D(centers=[e.position], half_sizes=[half_sizes],
                                                                     quaternions=[orientation], colors=[color]))
            if e.valid and e.body in self.trails:
                self.trails[e.body].append(np.asarray(e.position, dtype=np.float64))
                stream.log(f"world/trajectories/{e.body}", rr.LineStrips3D([np.array(self.trails[e.body])]))

    def _log_detections(self, measurement: FrameMeasurement) -> None:
        rr, stream = self.rr, self.stream
        for side, blobs in (("left", measurement.blobs_left), ("right", measurement.blobs_right)):
            stream.log(f"{side}/blobs", rr.Points2D(blobs.uv, radii=blobs.radius))
            stream.log(f"{side}/centroids", rr.Points2D(blobs.uv, radii=0.8))
        pairs_left, pairs_right = [], []
        for observation in measurement.bodies:
            both = (observation.blob_left >= 0) & (observation.blob_right >= 0)
            pairs_left += list(observation.blob_left[both])
            pairs_right += list(observation.blob_right[both])
        if not pairs_left and measurement.matches is not None:
            pairs_left, pairs_right = list(measurement.matches.left_index), list(measurement.matches.right_index)
        ids = np.arange(len(pairs_left), dtype=np.uint16)
        for side, blobs, index in (("left", measurement.blobs_left, pairs_left),
                                   ("right", measurement.blobs_right, pairs_right)):
            stream.log(f"{side}/pairs", rr.Points2D(blobs.uv[np.asarray(index, dtype=int)], radii=3.0, class_ids=ids))
        if measurement.points is not None:
            stream.log("world/markers", rr.Points3D(measurement.points.points, radii=0.004))

    def close(self) -> None:
        self.stream.flush()
        self.stream.disconnect()
