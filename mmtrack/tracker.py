"""The streaming tracker: stereo frames in, body poses with covariances out.

``Tracker`` is the one place that knows every stage. With ``smoother: none``
it runs the whole front end on each frame (:class:`~mmtrack.pipeline.FramePipeline`:
detection to identification) and reports each body's per-frame pose; otherwise
the tracking policy (:mod:`mmtrack.tracking`) follows each body by prediction
and feeds its sliding-window factor graph (:mod:`mmtrack.smoother`)::

    tracker = Tracker.from_files(rig="rig.yaml", bodies="bodies.yaml", config="tracker.yaml")
    for e in tracker.process(left_image, right_image, t):
        e.body, e.t, e.position, e.quaternion, e.covariance, e.valid
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from mmtrack.bodies import BodyModel, load_bodies
from mmtrack.config import TrackerConfig, load_config
from mmtrack.detect import Blobs
from mmtrack.detection_process import DetectionProcess
from mmtrack.errors import FrameError, MmtrackError
from mmtrack.estimate import PoseEstimate, estimate_from_pose
from mmtrack.io.rig_files import load_rig
from mmtrack.io.sources import StereoFrame
from mmtrack.pipeline import FrameMeasurement, FramePipeline
from mmtrack.rig import StereoRig


class Tracker:
    """Track rigid bodies in a stream of stereo frames."""

    def __init__(self, rig: StereoRig, bodies: Sequence[BodyModel], config: TrackerConfig | None = None) -> None:
        self.rig = rig
        self.bodies = list(bodies)
        self.config = config or TrackerConfig()
        needed = self.config.identification.min_markers
        for body in self.bodies:
            if len(body) < needed:
                raise MmtrackError(f"body '{body.name}' has {len(body)} markers but identification.min_markers is "
                                   f"{needed}: it could never be found")
        self.pipeline = FramePipeline(rig, self.bodies, self.config)
        self.tracks = None
        if self.config.smoother.enabled:
            from mmtrack.tracking import TrackManager

            self.tracks = TrackManager(rig, self.bodies, self.config, self.pipeline)
        self.last_measurement: FrameMeasurement | None = None
        #: lag-delayed smoothed estimates that became final during the last call
        self.smoothed: list[PoseEstimate] = []

    @classmethod
    def from_files(cls, rig: str | Path, bodies: str | Path, config: str | Path | None = None) -> Tracker:
        settings = load_config(config)
        return cls(load_rig(rig), load_bodies(bodies, settings.identification.distance_tolerance), settings)

    def process(self, left_image: np.ndarray, right_image: np.ndarray, t: float) -> list[PoseEstimate]:
        """Track one stereo frame at time ``t`` (seconds, mid-exposure).

        Returns the latest estimate of every body being tracked: per-frame fits
        with ``smoother: none``, else the smoother's filtered estimates
        (coasting ones with ``valid = False``). The lag-delayed smoothed
        estimates that became final are in :attr:`smoothed` when asked for
        (``smoother.smoothed``, ``smoother.estimate: smoothed`` or :meth:`keep_smoothed`).

        Raises :class:`~mmtrack.errors.FrameError` (a ``ValueError``) for an
        image that is not a numeric grey, BGR or BGRA array (or has NaN pixels), an
        image whose size is not the rig's — its calibration does not hold for
        it, and the poses would be wrong — or a time that is not finite. Time
        that does not advance restarts every track.
        """
        self.check_images(left_image, right_image)
        return self.process_detected(*self.pipeline.detect(left_image, right_image), t)

    def check_images(self, left_image: np.ndarray, right_image: np.ndarray) -> None:
        """Refuse images the rig cannot have taken (see :meth:`process`)."""
        width, height = self.rig.image_size
        for side, image in (("left", left_image), ("right", right_image)):
            if not isinstance(image, np.ndarray) or image.dtype.kind not in "uif":
                kind = f"a {image.dtype} array" if isinstance(image, np.ndarray) else type(image).__name__
                raise FrameError(f"{side} image must be a numeric numpy array (as cv2.imread gives), got {kind}")
            if image.dtype.kind == "f" and not np.isfinite(image).all():
                raise FrameError(f"{side} image has NaN or infinite pixels")
            if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
                raise FrameError(f"{side} image must be grey (H, W) or BGR/BGRA (H, W, 3|4), got shape {image.shape}")
            shape = np.shape(image)
            if len(shape) < 2 or (shape[1], shape[0]) != (width, height):
                size = f"{shape[1]}x{shape[0]}" if len(shape) >= 2 else f"of shape {shape}"
                raise FrameError(f"{side} image is {size}, but the rig was calibrated at {width}x{height} "
                                 f"(rig image_size{f': {self.rig.source}' if self.rig.source else ''})")

    def process_detected(self, blobs_left: Blobs, blobs_right: Blobs, t: float) -> list[PoseEstimate]:
        """:meth:`process` on a frame whose blobs were detected already (pipelined mode)."""
        if not np.isfinite(t):
            raise FrameError(f"frame time must be a finite number of seconds, got {t}")
        if self.tracks is None:
            measurement = self.pipeline.process_detected(blobs_left, blobs_right, t)
            self.last_measurement = measurement
            self.smoothed = []
            return [estimate_from_pose(o.body.name, t, o.fit.R, o.fit.t, o.fit.covariance, True, o.marker_index,
                                       "frame") for o in measurement.bodies if o.fit is not None]
        filtered, self.smoothed, self.last_measurement = self.tracks.update_detected(blobs_left, blobs_right, t)
        return filtered

    def _checked(self, frames: Iterable[StereoFrame]) -> Iterator[StereoFrame]:
        for frame in frames:
            self.check_images(frame.left, frame.right)
            yield frame

    #: frames detected ahead of the one being tracked in pipelined mode
    PIPELINE_DEPTH = 2

    def _detected_ahead(self, frames: Iterable[StereoFrame]) -> Iterator[tuple[StereoFrame, tuple[Blobs, Blobs]]]:
        """Frames with their detections, detected in a second process up to ``PIPELINE_DEPTH`` frames ahead.

        Detection keeps no tracking state — only each camera's noise estimate,
        which the worker's own detectors update in frame order — so the blobs
        are those this process would have found (``mmtrack/detection_process.py``).
        Frames are read here, in the caller's thread.
        """
        with DetectionProcess(self.config.detection, self.PIPELINE_DEPTH) as worker:
            yield from worker.detected(frames)

    def keep_smoothed(self) -> None:
        """Keep the lag-delayed smoothed estimates from now on (``smoother.smoothed: true``)."""
        if self.config.smoother.wants_smoothed:
            return
        self.config = replace(self.config, smoother=replace(self.config.smoother, smoothed=True))
        if self.tracks is not None:
            self.tracks.keep_smoothed(self.config)

    def finish(self) -> list[PoseEstimate]:
        """At the end of a stream: the smoothed estimates still inside the lag window."""
        return self.tracks.finish() if self.tracks is not None else []

    def track(self, frames: Iterable[StereoFrame], estimate: str | None = None,
              pipelined: bool | None = None) -> Iterator[tuple[int, list[PoseEstimate]]]:
        """Yield ``(frame index, estimates)`` for a stereo source.

        ``estimate`` is ``"filtered"`` (the latest estimate per frame) or
        ``"smoothed"`` (lag-delayed, each frame's estimate once the window has
        moved past it; the last ones when the stream ends). ``pipelined``
        (default ``tracking.pipelined``) detects the next frames in a second
        process while this one is tracked: the same estimates, in the same
        order, on two cores. (The tracker's own detectors then stay unused.)
        """
        estimate = estimate or self.config.smoother.estimate
        if estimate == "smoothed":
            self.keep_smoothed()
        pipelined = self.config.tracking.pipelined if pipelined is None else pipelined
        index = -1
        for frame, (blobs_left, blobs_right) in (self._detected_ahead(self._checked(frames)) if pipelined else
                                                 ((f, self.pipeline.detect(f.left, f.right))
                                                  for f in self._checked(frames))):
            index = frame.index
            filtered = self.process_detected(blobs_left, blobs_right, frame.t)
            if estimate == "smoothed" and self.tracks is not None:
                yield index, self.smoothed
            else:
                yield index, filtered
        if estimate == "smoothed" and self.tracks is not None:
            yield index, self.finish()
