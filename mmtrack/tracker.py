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
from mmtrack.estimate import PoseEstimate, estimate_from_pose
from mmtrack.io.sources import StereoFrame
from mmtrack.pipeline import FrameMeasurement, FramePipeline
from mmtrack.rig import StereoRig, load_rig


class Tracker:
    """Track rigid bodies in a stream of stereo frames."""

    def __init__(self, rig: StereoRig, bodies: Sequence[BodyModel], config: TrackerConfig | None = None) -> None:
        self.rig = rig
        self.bodies = list(bodies)
        self.config = config or TrackerConfig()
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
        """
        if self.tracks is None:
            measurement = self.pipeline.process(left_image, right_image, t)
            self.last_measurement = measurement
            self.smoothed = []
            return [estimate_from_pose(o.body.name, t, o.fit.R, o.fit.t, o.fit.covariance, True, o.marker_index,
                                       "frame") for o in measurement.bodies if o.fit is not None]
        filtered, self.smoothed, self.last_measurement = self.tracks.update(left_image, right_image, t)
        return filtered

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

    def track(self, frames: Iterable[StereoFrame],
              estimate: str | None = None) -> Iterator[tuple[int, list[PoseEstimate]]]:
        """Yield ``(frame index, estimates)`` for a stereo source.

        ``estimate`` is ``"filtered"`` (the latest estimate per frame) or
        ``"smoothed"`` (lag-delayed, each frame's estimate once the window has
        moved past it; the last ones when the stream ends).
        """
        estimate = estimate or self.config.smoother.estimate
        if estimate == "smoothed":
            self.keep_smoothed()
        index = -1
        for frame in frames:
            index = frame.index
            filtered = self.process(frame.left, frame.right, frame.t)
            if estimate == "smoothed" and self.tracks is not None:
                yield index, self.smoothed
            else:
                yield index, filtered
        if estimate == "smoothed" and self.tracks is not None:
            yield index, self.finish()
