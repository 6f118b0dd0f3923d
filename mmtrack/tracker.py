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

import gc
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from mmtrack.bodies import BodyModel, load_bodies
from mmtrack.config import TrackerConfig, load_config
from mmtrack.detect import Blobs, synthetic_marker_light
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
        self._launched: DetectionProcess | None = None  # the pipelined mode's worker, started by warm_up
        #: in the last pipelined run, how many frames the worker read from this process's memory itself (the others
        #: were copied into shared memory: ``mmtrack/detection_process.py``); None before any
        self.frames_pulled: int | None = None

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
            kind = image.dtype.kind if isinstance(image, np.ndarray) else ""
            if kind not in ("u", "i", "f"):
                given = f"a {image.dtype} array" if isinstance(image, np.ndarray) else type(image).__name__
                raise FrameError(f"{side} image must be a numeric numpy array (as cv2.imread gives), got {given}")
            if kind == "f" and not np.isfinite(image).all():
                raise FrameError(f"{side} image has NaN or infinite pixels")
            shape = image.shape
            if len(shape) not in (2, 3) or (len(shape) == 3 and shape[2] not in (1, 3, 4)):
                raise FrameError(f"{side} image must be grey (H, W) or BGR/BGRA (H, W, 3|4), got shape {shape}")
            if shape[1] != width or shape[0] != height:
                size = f"{shape[1]}x{shape[0]}"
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

    #: synthetic frames :meth:`warm_up` tracks: an acquisition, then enough followed frames to reach the smoother
    WARM_UP_FRAMES = 8

    def warm_up(self) -> int:
        """Run every stage on synthetic frames of this tracker's own bodies; returns the valid estimates made.

        numba loads each compiled kernel from its cache on the first call (a second or more on a small
        computer), and a live camera drops its frames meanwhile: calling this before the cameras start keeps
        them. A twin tracker does the work, so this one's state (tracks, noise estimates, the matcher's
        learned row offset) is untouched.

        With ``tracking.pipelined``, the detection worker is started first and loads its own kernels
        meanwhile; :meth:`track` then uses it (and closes it, whichever mode it runs in).

        Last, it collects the interpreter's garbage and freezes every object left out of later collections
        (:func:`gc.freeze`, process-wide). The imported libraries hold ~170k objects, and the collector's full
        pass over them stalls one frame by ~90 ms, once early in a stream and again whenever enough new
        objects have outlived their frames; frozen, they are no longer walked. (Frozen objects that later
        form unreachable cycles are not freed: the price of a flat latency, and small next to them.)
        """
        if self.config.tracking.pipelined and self._launched is None:
            self._launched = DetectionProcess(self.config.detection, self.PIPELINE_DEPTH)
            self._launched.launch()
        valid = 0
        followed = {body.name: False for body in self.bodies}
        for depth_scale, turn in _WARM_UP_PLACEMENTS:
            twin = Tracker(self.rig, self.bodies, self.config)
            counts = dict.fromkeys(followed, 0)
            for k, (left, right) in enumerate(_warm_up_frames(self.rig, self.bodies, self.WARM_UP_FRAMES,
                                                              depth_scale, turn)):
                for estimate in twin.process(left, right, k / 30.0):
                    counts[estimate.body] += estimate.valid
            valid += sum(counts.values())
            followed = {name: done or counts[name] >= self.WARM_UP_FRAMES - 1 for name, done in followed.items()}
            if all(followed.values()):
                break
        _load_rare_kernels(self.rig, self.bodies)
        if self._launched is not None:
            self._launched.wait_ready()  # a new interpreter and its imports: it may take longer than this did
        del twin
        gc.collect()
        gc.freeze()
        return valid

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
        launched, self._launched = self._launched, None
        with launched or DetectionProcess(self.config.detection, self.PIPELINE_DEPTH) as worker:
            try:
                yield from worker.detected(frames)
            finally:
                self.frames_pulled = worker.frames_pulled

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
        if not pipelined and self._launched is not None:  # warmed up for the pipelined mode, asked for the other
            self._launched.close()
            self._launched = None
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


def _load_rare_kernels(rig: StereoRig, bodies: Sequence[BodyModel]) -> None:
    """Call, once, the compiled kernels that the warm-up's frames cannot reach but a user's stream may, with the
    argument types of their callers, so that their first real call does not load them (15-20 ms each, on
    generated scenes): taking the matcher's learned row offset off a detection (it learns one only from a
    rig's real rectification error, over many frames), and a flat body's mirror pose (fitted only where the
    body is far enough for the two poses to look alike), and identification's general refinement loop's test
    (where a gate leaves a marker a choice of detections)."""
    from mmtrack.associate import too_little_to_fit
    from mmtrack.pose import mirrored_start

    width, height = rig.image_size
    rig.shift_rectified_rows(np.array([[width / 2, height / 2]]), np.zeros(1), "right")
    too_little_to_fit(np.zeros(1, np.int64), np.zeros(1, np.int64), 3)
    for body in bodies:
        mirrored_start(np.asarray(body.markers, dtype=np.float64), np.eye(3), np.array([0.0, 0.0, 1.0]))


#: where :meth:`Tracker.warm_up` puts the bodies, (depth as a multiple of the nearest, turn about the line of sight in
#: radians), tried in turn until each body has been followed through the frames: a body of the user's may not be
#: found at the first (two of sixteen generated scenes: markers hidden or merged, facing the cameras up close),
#: and then the whole tracking path stayed cold, its kernels loaded by the first real frames (~170 ms)
_WARM_UP_PLACEMENTS = ((1.0, 0.0), (2.0, 0.7), (3.0, 1.6), (1.5, 2.5))


def _warm_up_frames(rig: StereoRig, bodies: Sequence[BodyModel], count: int, depth_scale: float = 1.0,
                    turn: float = 0.0) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Stereo frames of the bodies one above the other (rows apart, so that stereo matching cannot confuse
    them), facing the cameras and turned by ``turn`` about the line of sight, drifting slowly: bright
    soft-edged discs on a dark background, as a minimal exposure sees retroreflectors. ``depth_scale``
    times the depth at which a body spans a quarter of the image's width."""
    from mmtrack.geometry import so3_exp

    width, height = rig.image_size
    focal = float(rig.left.K[0, 0])
    toward_cameras = np.array([0.0, 0.0, -1.0])
    placed = []
    for i, body in enumerate(bodies):
        centred = body.markers - body.markers.mean(axis=0)
        extent = max(float(np.ptp(centred, axis=0).max()), body.marker_diameter)
        band = min(0.25 * width, 0.6 * height / len(bodies))  # pixels the body may span
        depth = max(focal * extent / band, 0.3) * depth_scale
        normal = np.asarray(body.normal, dtype=np.float64)
        axis = np.cross(normal, toward_cameras)  # turn the body's normal towards the cameras
        angle = float(np.arctan2(np.linalg.norm(axis), normal @ toward_cameras))
        if np.linalg.norm(axis) > 1e-9:
            R = so3_exp(axis / np.linalg.norm(axis) * angle)
        else:
            R = np.eye(3) if angle < np.pi / 2 else so3_exp(np.array([np.pi, 0.0, 0.0]))
        R = so3_exp(np.array([0.0, 0.0, turn])) @ R
        down = ((i + 0.5) / len(bodies) - 0.5) * height * depth / focal
        centre = np.array([0.0, down, depth]) - R @ body.markers.mean(axis=0)
        placed.append((body, R, centre, depth))
    rows, columns = np.mgrid[0:height, 0:width]
    for k in range(count):
        images = [np.full((height, width), 12.0), np.full((height, width), 12.0)]
        for body, R, centre, depth in placed:
            drift = np.array([0.002 * k, 0.001 * k, 0.0]) * depth
            points = body.markers @ R.T + centre + drift
            radius = max(focal * body.marker_diameter / 2 / depth, 2.0)
            for image, uv in zip(images, rig.project(points), strict=True):
                for u, v in uv:
                    if not (np.isfinite(u) and np.isfinite(v) and 0 <= u < width and 0 <= v < height):
                        continue
                    # a disc with soft edges, exactly centred: sub-pixel accurate, as the detector's model expects
                    box = (slice(max(int(v - radius - 4), 0), int(v + radius + 5)),
                           slice(max(int(u - radius - 4), 0), int(u + radius + 5)))
                    distance = np.hypot(columns[box] - u, rows[box] - v)
                    image[box] += synthetic_marker_light(distance, radius)
        yield np.clip(images[0], 0, 255).astype(np.uint8), np.clip(images[1], 0, 255).astype(np.uint8)
