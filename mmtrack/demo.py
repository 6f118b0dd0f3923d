"""`mmtrack demo`: the paper's testbed rendered, tracked and scored, with no hardware and no downloads."""

from __future__ import annotations

import time

import numpy as np

from mmtrack.config import SmootherConfig, TrackerConfig, load_config
from mmtrack.eval.harness import track_frames
from mmtrack.eval.metrics import nees, rmse_position_rotation
from mmtrack.sim.record import render_frames
from mmtrack.sim.testbed import TESTBED_CONFIG, get_scenario, paper_rig
from mmtrack.tracker import Tracker


def _line(label: str, errors: list, frames: int, extra: str = "") -> str:
    position, rotation = rmse_position_rotation(np.array(errors))
    return (f"  {label:<22s} {len(errors):3d}/{frames} frames  position RMSE {1e3 * position:6.3f} mm  "
            f"rotation RMSE {np.rad2deg(rotation):6.3f} deg{extra}")


def run_demo(scenario_name: str = "demo", seed: int = 0) -> list[str]:
    """Render, track (per-frame and smoothed), compare with the truth; returns the report lines."""
    scenario = get_scenario(scenario_name)
    rig = paper_rig()
    body = scenario.bodies[0]
    lines = [f"mmtrack demo: '{scenario.name}': {scenario.description}",
             f"  640x480 NIR pair, baseline {rig.baseline:.3f} m, exposure 500 us; body '{body.name}' with "
             f"{len(body)} discs of 30 mm; {scenario.frames} frames at {scenario.fps:.0f} FPS"]
    start = time.perf_counter()
    frames = list(render_frames(scenario, rig, seed=seed))
    render_s = time.perf_counter() - start
    lines.append(f"  rendered {len(frames)} stereo frames in {render_s:.2f} s "
                 f"({1e3 * render_s / len(frames):.1f} ms a frame, truth included)")
    configs = {"per-frame pose": TrackerConfig(smoother=SmootherConfig(enabled=False)),
               "GTSAM smoother": load_config(TESTBED_CONFIG)}
    # The compiled kernels are built on the first run after an install (and loaded from numba's cache after):
    # warm them on throwaway trackers, so that the rates below are the tracker's, not the compiler's.
    start = time.perf_counter()
    for config in configs.values():
        warm = Tracker(rig, scenario.bodies, config)
        for frame in frames[:3]:
            warm.process(frame.left, frame.right, frame.t)
    lines.append(f"  compiled kernels ready in {time.perf_counter() - start:.1f} s (built once per install)")
    for label, config in configs.items():
        tracker = Tracker(rig, scenario.bodies, config)
        tracker.keep_smoothed()
        run = track_frames(tracker, frames)
        matched = run.matched(frames, body.name)
        latest = [error for _, _, error in matched]
        scores = [nees(error, e.covariance) for _, e, error in matched]
        name = label if label == "per-frame pose" else "filtered (latest)"
        lines.append(_line(name, latest, len(frames), f"  mean NEES {np.mean(scores):5.2f} (6 = honest)  "
                                                      f"{len(frames) / run.seconds:.0f} frames/s"))
        if label == "GTSAM smoother":
            lagged = [error for _, _, error in run.matched(frames, body.name, smoothed=True)]
            lines.append(_line(f"smoothed (lag {config.smoother.lag:.1f} s)", lagged, len(frames)))
    lines.append("  errors against the simulator's exact truth; `mmtrack bench` times each stage on one core")
    return lines
