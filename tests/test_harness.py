"""The shared track-and-score harness: estimates lined up with the frames they belong to."""

from __future__ import annotations

from mmtrack.config import SmootherConfig, TrackerConfig
from mmtrack.eval.harness import track_frames
from mmtrack.sim.record import render_frames
from mmtrack.sim.testbed import get_scenario, paper_rig
from mmtrack.tracker import Tracker


def test_every_estimate_is_keyed_to_the_frame_of_its_time() -> None:
    rig, scenario = paper_rig(), get_scenario("two-bodies")
    frames = list(render_frames(scenario, rig, seed=2, frames=25))
    tracker = Tracker(rig, scenario.bodies, TrackerConfig(smoother=SmootherConfig(lag=0.1)))
    tracker.keep_smoothed()
    run = track_frames(tracker, frames)
    names = {b.name for b in scenario.bodies}
    assert {body for body, _ in run.filtered} == names and len(run.decisions) == len(frames)
    for runs in (run.filtered, run.smoothed):
        for (body, k), e in runs.items():
            assert e.body == body and e.t == frames[k].t
    # the window's frames are all made final by finish(): every filtered frame has its smoothed estimate
    assert set(run.smoothed) == {key for key, e in run.filtered.items() if e.valid}
    matched = run.matched(frames, "plate")
    assert [f.index for f, _, _ in matched] == sorted(k for (body, k), e in run.filtered.items()
                                                       if body == "plate" and e.valid)
