"""Track a rendered scenario and line the estimates up with its frames: the one harness the demo, the accuracy
benchmark, the generalization suite and the tests share.

Estimates are keyed by ``(body, frame index)``. A filtered estimate belongs to
the frame that produced it; a lag-delayed smoothed one carries only its time,
and is matched to the frame with that time (frame times are exact floats from
the same source, so they are compared rounded to the nanosecond).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from mmtrack.estimate import PoseEstimate
from mmtrack.eval.metrics import pose_error
from mmtrack.sim.record import SimFrame
from mmtrack.tracker import Tracker

Key = tuple[str, int]


@dataclass
class TrackedRun:
    """What a tracker made of a sequence of frames.

    Attributes:
        filtered: each frame's estimates as they were output (the per-frame pose without a smoother).
        smoothed: the lag-delayed smoothed estimates, matched to their frames (empty without a smoother).
        decisions: per frame, each body's tracking decision (``Tracker.tracks.last_decisions``; empty without one).
        seconds: wall time of the tracking alone.
    """

    filtered: dict[Key, PoseEstimate]
    smoothed: dict[Key, PoseEstimate]
    decisions: list[dict[str, str]]
    seconds: float

    def matched(self, frames: Sequence[SimFrame], body: str,
                smoothed: bool = False) -> list[tuple[SimFrame, PoseEstimate, np.ndarray]]:
        """The body's valid estimates in frame order, each with its frame and its (6,) error against the frame's
        truth (:func:`~mmtrack.eval.metrics.pose_error`)."""
        estimates = self.smoothed if smoothed else self.filtered
        out = []
        for frame in frames:
            e = estimates.get((body, frame.index))
            if e is not None and e.valid:
                out.append((frame, e, pose_error(e.position, e.rotation, frame.truth[body])))
        return out


def track_frames(tracker: Tracker, frames: Sequence[SimFrame],
                 on_frame: Callable[[SimFrame, list[PoseEstimate]], None] | None = None) -> TrackedRun:
    """Every frame through ``tracker`` in order, then ``finish()``; smoothed estimates are kept when the tracker
    keeps them (``Tracker.keep_smoothed``). ``on_frame`` sees each frame with its filtered estimates."""
    index_at = {_time_key(f.t): f.index for f in frames}
    filtered: dict[Key, PoseEstimate] = {}
    smoothed: dict[Key, PoseEstimate] = {}
    decisions: list[dict[str, str]] = []

    def keep(estimates: list[PoseEstimate]) -> None:
        for e in estimates:
            index = index_at.get(_time_key(e.t))
            if index is not None:
                smoothed[(e.body, index)] = e

    start = time.perf_counter()
    for frame in frames:
        estimates = tracker.process(frame.left, frame.right, frame.t)
        for e in estimates:
            filtered[(e.body, frame.index)] = e
        keep(tracker.smoothed)
        decisions.append(dict(tracker.tracks.last_decisions) if tracker.tracks is not None else {})
        if on_frame is not None:
            on_frame(frame, estimates)
    keep(tracker.finish())
    return TrackedRun(filtered, smoothed, decisions, time.perf_counter() - start)


def _time_key(t: float) -> float:
    return round(float(t), 9)
