"""Benchmarks: what each stage costs and how accurate the tracker is, printed as figures.

Speed targets are checked here, not in timed unit tests (a busy machine would
make those flaky). ``run_speed`` pins the process to one core and OpenCV to one
thread, renders a scenario once, then times every stage on the same frames.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from mmtrack.bodies import identify_bodies
from mmtrack.config import TrackerConfig
from mmtrack.pose import StereoObservations, fit_pose, kabsch, residuals_and_jacobian
from mmtrack.sim.record import render_frames
from mmtrack.sim.render import NirRenderer
from mmtrack.sim.testbed import get_scenario, paper_rig
from mmtrack.tracker import Tracker


def pin_to_one_core() -> str:
    """Run on one core with single-threaded OpenCV, as the speed targets are stated."""
    cv2.setNumThreads(1)
    try:
        core = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {core})
        return f"core {core}, OpenCV 1 thread"
    except (AttributeError, OSError):
        return "OpenCV 1 thread (core affinity not available)"


def _times(function: Callable[[], object], repeat: int) -> np.ndarray:
    out = np.empty(repeat)
    for i in range(repeat):
        start = time.perf_counter()
        function()
        out[i] = time.perf_counter() - start
    return out


@dataclass
class StageTiming:
    name: str
    ms: np.ndarray

    def line(self) -> str:
        return (f"  {self.name:<34s} median {np.median(self.ms):7.3f} ms   p99 {np.percentile(self.ms, 99):7.3f} ms")


def run_speed(scenario_name: str = "occlusion", frames: int = 120, seed: int = 0) -> list[str]:
    """Per-stage and end-to-end timings; returns the report lines."""
    lines = [f"speed: scenario '{scenario_name}', {frames} frames, {pin_to_one_core()}"]
    scenario = get_scenario(scenario_name)
    rig = paper_rig()
    renderer = NirRenderer(rig, scenario.nir_settings(), seed=seed)
    scene = scenario.scene()
    renderer.render(scene, 0.0, 0)  # ray tables
    times = scenario.times[:frames]
    render_ms = np.array([1e3 * _times(lambda t=t, k=k: renderer.render(scene, float(t), k), 1)[0]
                          for k, t in enumerate(times)])
    sim_frames = list(render_frames(scenario, rig, seed=seed, frames=frames))
    config = TrackerConfig()
    tracker = Tracker(rig, scenario.bodies, config)
    pipeline = tracker.pipeline
    stage: dict[str, list[float]] = {k: [] for k in ("detect (one image)", "match", "triangulate", "identify",
                                                     "Kabsch", "per-frame Gauss-Newton pose")}
    for frame in sim_frames:
        start = time.perf_counter()
        blobs_left = pipeline.detector_left.detect(frame.left)
        stage["detect (one image)"].append(time.perf_counter() - start)
        blobs_right = pipeline.detector_right.detect(frame.right)
        start = time.perf_counter()
        matches = pipeline.matcher.match(blobs_left, blobs_right)
        stage["match"].append(time.perf_counter() - start)
        from mmtrack.triangulate import triangulate_matches

        start = time.perf_counter()
        points = triangulate_matches(rig, matches, config.triangulation.max_reprojection_px,
                                     blobs_left.sigma[matches.left_index], blobs_right.sigma[matches.right_index])
        stage["triangulate"].append(time.perf_counter() - start)
        start = time.perf_counter()
        found = identify_bodies(scenario.bodies, points.points, config.identification.distance_tolerance,
                                config.identification.min_markers, points.covariance,
                                config.identification.distance_sigmas)
        stage["identify"].append(time.perf_counter() - start)
        for match in found:
            li, ri = points.left_index[match.point_index], points.right_index[match.point_index]
            obs = StereoObservations(match.body.markers[match.marker_index], blobs_left.uv[li], blobs_right.uv[ri],
                                     blobs_left.sigma[li], blobs_right.sigma[ri])
            start = time.perf_counter()
            R0, t0 = kabsch(obs.model, points.points[match.point_index])
            stage["Kabsch"].append(time.perf_counter() - start)
            start = time.perf_counter()
            fit_pose(rig, obs, R0, t0)
            stage["per-frame Gauss-Newton pose"].append(time.perf_counter() - start)
    end_to_end = []
    smoother_ms = []
    for frame in sim_frames:
        start = time.perf_counter()
        measurement = tracker.pipeline.process(frame.left, frame.right, frame.t)
        middle = time.perf_counter()
        tracker.smoother.update(measurement)
        end = time.perf_counter()
        end_to_end.append(end - start)
        smoother_ms.append(end - middle)
    lines.append(StageTiming("render one stereo frame (simulator)", render_ms).line())
    for name, values in stage.items():
        lines.append(StageTiming(name, 1e3 * np.array(values)).line())
    lines.append(StageTiming("smoother update + marginals", 1e3 * np.array(smoother_ms)).line())
    total = 1e3 * np.array(end_to_end[10:])  # after the first frames have warmed the caches
    lines.append(StageTiming("end to end (stereo pair -> smoothed pose)", total).line())
    lines.append(f"  throughput {1e3 / np.mean(total):.0f} stereo frames/s (target >= 300, goal 500)")
    return lines


def run_accuracy(scenarios: list[str], seed: int = 0, frames: int | None = None,
                 config: TrackerConfig | None = None) -> list[str]:
    """Per-frame, filtered and smoothed RMSE against the simulator's truth, and the mean NEES."""
    from mmtrack.config import SmootherConfig
    from mmtrack.eval.metrics import nees, pose_error, rmse_position_rotation

    rig = paper_rig()
    lines = ["accuracy (RMSE against the simulator's exact truth; NEES: 6 is honest)"]
    for name in scenarios:
        scenario = get_scenario(name)
        sim_frames = list(render_frames(scenario, rig, seed=seed, frames=frames))
        body = scenario.bodies[0].name
        results = {}
        for label, settings in (("per-frame", TrackerConfig(smoother=SmootherConfig(enabled=False))),
                                ("smoother", config or TrackerConfig())):
            tracker = Tracker(rig, scenario.bodies, settings)
            filtered, smoothed = {}, {}
            for frame in sim_frames:
                for e in tracker.process(frame.left, frame.right, frame.t):
                    filtered[(e.body, frame.index)] = e
                smoothed.update({(e.body, round(e.t * scenario.fps)): e for e in tracker.smoothed})
            smoothed.update({(e.body, round(e.t * scenario.fps)): e for e in tracker.finish()})
            results[label] = filtered
            if label == "smoother":
                results["filtered"], results["smoothed"] = filtered, smoothed
                del results["smoother"]
        lines.append(f"  {name} ({len(sim_frames)} frames)")
        for label, estimates in results.items():
            errors, scores = [], []
            for frame in sim_frames:
                e = estimates.get((body, frame.index))
                if e is not None and e.valid:
                    errors.append(pose_error(e.position, e.rotation, frame.truth[body]))
                    scores.append(nees(errors[-1], e.covariance))
            if not errors:
                lines.append(f"    {label:<10s} no valid estimate")
                continue
            position, rotation = rmse_position_rotation(np.array(errors))
            lines.append(f"    {label:<10s} {len(errors):4d} valid  position {1e3 * position:7.3f} mm  rotation "
                         f"{np.rad2deg(rotation):6.3f} deg  mean NEES {np.mean(scores):6.2f}")
    return lines


def run_cramer_rao(seed: int = 11) -> list[str]:
    """Per-frame pose error against the Cramér–Rao bound on every static trial.

    The bound is ``sigma^2 (J^T J)^-1`` with J the stereo reprojection Jacobian at
    the true pose and sigma the centroid error measured on the trial itself.
    """
    from mmtrack.config import SmootherConfig
    from mmtrack.eval.metrics import pose_error
    from mmtrack.marker_image import marker_image_centres
    from mmtrack.sim.testbed import scenarios

    rig = paper_rig()
    lines = ["per-frame RMS error / Cramer-Rao bound, axes x y z rx ry rz (static trials, 60 frames each)"]
    for name in (n for n in scenarios() if n.startswith("static")):
        scenario = get_scenario(name)
        body = scenario.bodies[0]
        tracker = Tracker(rig, scenario.bodies, TrackerConfig(smoother=SmootherConfig(enabled=False)))
        errors, pixel = [], []
        truth_left = truth_right = T = None
        for frame in render_frames(scenario, rig, seed=seed):
            T = frame.truth[body.name]
            truth_left, truth_right = marker_image_centres(rig, body.markers, np.asarray(body.normal),
                                                           body.marker_diameter / 2, body.marker_type, T)
            estimates = tracker.process(frame.left, frame.right, frame.t)
            m = tracker.last_measurement
            for detected, truth in ((m.blobs_left.uv, truth_left), (m.blobs_right.uv, truth_right)):
                for target in truth:
                    if len(detected):
                        d = detected[int(np.argmin(np.linalg.norm(detected - target, axis=1)))] - target
                        if np.linalg.norm(d) < 2:
                            pixel.append(d)
            errors += [pose_error(e.position, e.rotation, T) for e in estimates]
        sigma = float(np.sqrt(np.mean(np.array(pixel) ** 2)))
        n = len(body.markers)
        obs = StereoObservations(body.markers, truth_left, truth_right, np.full(n, sigma), np.full(n, sigma))
        _, J = residuals_and_jacobian(rig, obs, T[:3, :3], T[:3, 3])
        bound = np.sqrt(np.diag(np.linalg.inv(J.T @ J)))
        rms = np.sqrt(np.mean(np.array(errors) ** 2, axis=0))
        ratio = " ".join(f"{v:4.2f}" for v in rms / bound)
        lines.append(f"  {name:<22s} found {len(errors):2d}/60  centroid sigma {sigma:.4f} px  ratio {ratio}")
    return lines
