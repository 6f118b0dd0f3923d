"""The speed benchmark's protocol: what it times, in which order (its figures are printed, not asserted)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from mmtrack import bench


def test_tracker_and_apriltag_are_timed_in_turns_over_the_same_minutes() -> None:
    """Each block of frames goes to the tracker, then as many images to AprilTag; every frame and image is timed
    once, and both lose the same warm-up frames, so the ratio's two means come from the same stretch of time."""
    calls: list[tuple[str, int]] = []

    class Tracker:
        def process(self, left, right, t):
            calls.append(("track", int(t)))

    frames = [SimpleNamespace(left=None, right=None, t=float(k)) for k in range(75)]
    images = [np.full((2, 2), k, np.uint8) for k in range(7)]
    track_ms, tag_ms = bench._interleaved_with_apriltag(Tracker(), frames, lambda image: calls.append(
        ("tag", int(image[0, 0]))), images)

    block = bench._ALTERNATION_BLOCK
    assert calls[0] == ("tag", 0)  # the untimed first call, which allocates AprilTag's buffers
    timed = calls[1:]
    expected: list[tuple[str, int]] = []
    for first in range(0, len(frames), block):
        expected += [("track", k) for k in range(first, min(first + block, len(frames)))]
        expected += [("tag", k % len(images)) for k in range(first, first + block)]
    assert timed == expected
    skip = min(10, len(frames) // 5)
    assert len(track_ms) == len(frames) - skip
    assert len(tag_ms) == len(expected) - len(frames) - skip
    assert np.all(track_ms >= 0) and np.all(tag_ms >= 0)
