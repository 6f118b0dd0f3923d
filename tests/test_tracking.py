"""The tracking policy: follow by prediction, identify only when needed, never gate a correct frame out."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mmtrack.config import SmootherConfig, TrackerConfig, TrackingConfig
from mmtrack.sim.record import render_frames
from mmtrack.sim.testbed import paper_rig, wander_scenario
from mmtrack.tracker import Tracker

RIG = paper_rig()


def test_a_moving_body_is_followed_without_identification_and_checked_periodically() -> None:
    """180 frames of a body moving as white noise on acceleration (the motion model's own kind), always in view."""
    scenario = wander_scenario(3, duration=6.0, acceleration_noise=0.05, angular_acceleration_noise=0.1)
    config = TrackerConfig(smoother=SmootherConfig(acceleration_noise=0.05, angular_acceleration_noise=0.1),
                           tracking=TrackingConfig(check_every=25))
    tracker = Tracker(RIG, scenario.bodies, config)
    identified = 0
    for frame in render_frames(scenario, RIG, seed=3):
        estimates = tracker.process(frame.left, frame.right, frame.t)
        assert [e.valid for e in estimates] == [True]
        identified += tracker.last_measurement.identification is not None
    decisions = tracker.tracks.decisions
    print(decisions, f"identification ran on {identified} of {scenario.frames} frames")
    assert decisions.get("acquire") == 1
    # a correct frame fails the gate with probability 1e-6: none of 180 should
    assert decisions.get("follow") == scenario.frames - 1
    # identification: the acquisition (frame 0), then a check once 25 frames have been followed since the last
    assert identified == 1 + len(range(26, scenario.frames, 25))


def test_no_checks_when_switched_off() -> None:
    scenario = wander_scenario(5, duration=2.0)
    config = dataclasses.replace(TrackerConfig(), tracking=TrackingConfig(check_every=0))
    tracker = Tracker(RIG, scenario.bodies, config)
    identified = 0
    for frame in render_frames(scenario, RIG, seed=5):
        tracker.process(frame.left, frame.right, frame.t)
        identified += tracker.last_measurement.identification is not None
    assert identified == 1


def test_time_that_does_not_advance_restarts_the_tracks(caplog) -> None:
    """A recording played twice, or a repeated stamp: the windows start again instead of failing, and the
    module's logger says so."""
    import logging

    from mmtrack.config import TrackerConfig
    from mmtrack.sim.record import render_frames
    from mmtrack.sim.testbed import get_scenario, paper_rig
    from mmtrack.tracker import Tracker

    rig, scenario = paper_rig(), get_scenario("demo")
    frames = list(render_frames(scenario, rig, seed=4, frames=12))
    tracker = Tracker(rig, scenario.bodies, TrackerConfig())
    seen = []
    with caplog.at_level(logging.INFO, logger="mmtrack.tracking"):
        for frame in frames + frames[:6] + frames[5:6]:  # back to the start, then one stamp twice
            seen += [e for e in tracker.process(frame.left, frame.right, frame.t) if e.valid]
    assert len(seen) == len(frames) + 7
    assert tracker.tracks.decisions.get("acquire", 0) == 3
    messages = [r.getMessage() for r in caplog.records if r.name == "mmtrack.tracking"]
    assert sum("acquire" in m for m in messages) == 3 and sum("track dropped" in m for m in messages) == 2


def test_frames_the_rig_cannot_have_taken_are_refused() -> None:
    from mmtrack.config import TrackerConfig
    from mmtrack.errors import FrameError
    from mmtrack.sim.record import render_frames
    from mmtrack.sim.testbed import get_scenario, paper_rig
    from mmtrack.tracker import Tracker

    rig, scenario = paper_rig(), get_scenario("demo")
    frame = next(iter(render_frames(scenario, rig, seed=1, frames=1)))
    tracker = Tracker(rig, scenario.bodies, TrackerConfig())
    for t in (float("nan"), float("inf")):
        with pytest.raises(FrameError, match="finite"):
            tracker.process(frame.left, frame.right, t)
    big = np.zeros((960, 1280), np.uint8)
    with pytest.raises(ValueError, match="left image is 1280x960"):
        tracker.process(big, frame.right, 0.0)
    with pytest.raises(FrameError, match="right image is 640x481"):
        tracker.process(frame.left, np.zeros((481, 640), np.uint8), 0.0)
    assert tracker.process(frame.left, frame.right, 0.0)  # a good frame after the refused ones is tracked


def test_a_body_with_fewer_markers_than_identification_needs_is_refused() -> None:
    from mmtrack.errors import MmtrackError
    from mmtrack.sim.testbed import get_scenario

    scenario = get_scenario("demo")  # a body of 4 markers
    config = dataclasses.replace(TrackerConfig(), identification=dataclasses.replace(
        TrackerConfig().identification, min_markers=5))
    with pytest.raises(MmtrackError, match="'plate4' has 4 markers but identification.min_markers is 5"):
        Tracker(paper_rig(), scenario.bodies, config)


def test_a_check_that_finds_the_other_minimum_of_a_flat_body_disagrees() -> None:
    """A flat body far away has a second minimum of its pose, a flip away, that claims the same detections: a
    track followed in it is wrong although every detection is the right marker, and the periodic check must say
    so (it compared only which detection is which marker)."""
    import cv2

    from mmtrack.tracking import _disagree

    scenario = wander_scenario(1, duration=0.2)
    frame = next(iter(render_frames(scenario, RIG, seed=1)))
    tracker = Tracker(RIG, scenario.bodies, TrackerConfig())
    tracker.process(frame.left, frame.right, frame.t)
    (found,) = tracker.last_measurement.identification.accepted
    flipped = cv2.Rodrigues(np.array([0.0, 0.5, 0.0]))[0] @ found.fit.R
    assert not _disagree(found, found, found.fit.R)
    assert not _disagree(found, found, cv2.Rodrigues(np.array([0.0, 0.05, 0.0]))[0] @ found.fit.R)  # noise
    assert _disagree(found, found, flipped)
