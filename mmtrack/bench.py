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
from functools import partial

import cv2
import numpy as np

from mmtrack.config import TrackerConfig
from mmtrack.detect import BlobDetector
from mmtrack.errors import MmtrackError
from mmtrack.geometry import se3, so3_exp
from mmtrack.pose import StereoObservations, residuals_and_jacobian
from mmtrack.sim.nir import NirRenderer
from mmtrack.sim.record import render_frames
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
    render_ms = np.array([1e3 * _times(partial(renderer.render, scene, float(t), k), 1)[0]
                          for k, t in enumerate(times)])
    sim_frames = list(render_frames(scenario, rig, seed=seed, frames=frames))
    config = TrackerConfig()
    pipeline = Tracker(rig, scenario.bodies, config).pipeline
    # every stage once first: the compiled kernels are loaded from numba's cache on their first call
    warm_left, warm_right = pipeline.detect(sim_frames[0].left, sim_frames[0].right)
    pipeline.identifier.identify(warm_left, warm_right, pipeline.stereo(warm_left, warm_right)[1], pipeline.row_offset)
    stage: dict[str, list[float]] = {k: [] for k in ("detect (one image)", "match + triangulate",
                                                     "identify (every hypothesis, per-frame poses)")}
    for frame in sim_frames:
        start = time.perf_counter()
        blobs_left = pipeline.detector_left.detect(frame.left)
        stage["detect (one image)"].append(time.perf_counter() - start)
        blobs_right = pipeline.detector_right.detect(frame.right)
        start = time.perf_counter()
        _, points = pipeline.stereo(blobs_left, blobs_right)
        stage["match + triangulate"].append(time.perf_counter() - start)
        start = time.perf_counter()
        pipeline.identifier.identify(blobs_left, blobs_right, points, pipeline.row_offset)
        stage["identify (every hypothesis, per-frame poses)"].append(time.perf_counter() - start)
    lines.append(StageTiming("render one stereo frame (simulator)", render_ms).line())
    for name, values in stage.items():
        lines.append(StageTiming(name, 1e3 * np.array(values)).line())
    from mmtrack.config import SmootherConfig

    per_frame_ms = _end_to_end_ms(_warmed(Tracker(rig, scenario.bodies,
                                                  TrackerConfig(smoother=SmootherConfig(enabled=False)))), sim_frames)
    lines.append(StageTiming("end to end, per frame (smoother: none)", per_frame_ms).line())
    try:
        tag_detect, tag_images, tag_found = apriltag_baseline(frames, seed)
    except MmtrackError as exc:  # the baseline is an extra ([eval])
        tag_line = f"  AprilTag 3: not measured ({exc})"
        ms, tag_ms = _end_to_end_ms(_warmed(Tracker(rig, scenario.bodies, config)), sim_frames), None
    else:
        ms, tag_ms = _interleaved_with_apriltag(_warmed(Tracker(rig, scenario.bodies, config)), sim_frames,
                                                tag_detect, tag_images)
        tag_line = (StageTiming("AprilTag 3 (tag36h11, quad_decimate 2, 1 thread)", tag_ms).line()
                    + f"   tag found in {100 * tag_found:.0f}% of frames")
    lines.append(StageTiming("end to end, followed by prediction + smoother", ms).line())
    lines.append(f"  latency, image pair in to filtered pose with covariance out: p50 {np.median(ms):.3f} ms  "
                 f"p99 {np.percentile(ms, 99):.3f} ms  max {ms.max():.3f} ms")
    lines.append(f"  throughput {1e3 / np.mean(ms):.0f} stereo frames/s with the smoother")
    two = get_scenario("two-bodies")
    two_ms = _end_to_end_ms(_warmed(Tracker(rig, two.bodies, config)),
                            list(render_frames(two, rig, seed=seed, frames=frames)))
    lines.append(StageTiming(f"end to end, two bodies ({two.name})", two_ms).line())
    lines.append(tag_line)
    if tag_ms is not None:
        lines.append(f"  throughput against AprilTag 3 on the same core, timed in alternating blocks of "
                     f"{_ALTERNATION_BLOCK} frames: {np.mean(tag_ms) / np.mean(ms):.1f}x")
    lines += run_pipelined(rig, scenario.bodies, sim_frames, config)
    return lines


def _warmed(tracker: Tracker) -> Tracker:
    """The tracker as ``mmtrack track`` runs it: :meth:`Tracker.warm_up` first, which loads the compiled kernels
    and takes the libraries' objects out of the garbage collector's full passes. Such a pass took 90-130 ms in
    rehearsals of the bench and fell where it happened to, in the tracker's frames or in AprilTag's: in either
    program's 140 timed frames it moves the ratio by ~10%, by the luck of the run."""
    tracker.warm_up()
    return tracker


def _end_to_end_ms(tracker: Tracker, frames: list, skip: int | None = None) -> np.ndarray:
    """Per-frame wall time of ``tracker.process``, from frame ``skip`` on (default: once the first frames
    have warmed the caches)."""
    ms = 1e3 * np.array([_times(partial(tracker.process, f.left, f.right, f.t), 1)[0] for f in frames])
    return ms[_warm_up_frames(len(ms)) if skip is None else skip:]


def _warm_up_frames(count: int) -> int:
    """Frames of a timed run left out while the first ones warm the caches."""
    return min(10, count // 5)


#: frames each of the tracker and AprilTag 3 take in turn while their ratio is timed
_ALTERNATION_BLOCK = 30


def _interleaved_with_apriltag(tracker: Tracker, frames: list, tag_detect: Callable[[np.ndarray], object],
                               tag_images: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame ms of ``tracker.process`` (as :func:`_end_to_end_ms`) and of AprilTag 3, timed in turns.

    The host's speed drifts by up to 1.5x within a minute, and two figures
    timed a few seconds apart made the ratio between them swing from 4x to
    8x on unchanged code. In blocks of ``_ALTERNATION_BLOCK`` frames each, both
    see the same drift, and the ratio of their means is the two programs'.
    """
    tag_detect(tag_images[0])  # AprilTag's first call allocates its buffers
    track_ms, tag_ms = [], []
    for first in range(0, len(frames), _ALTERNATION_BLOCK):
        for frame in frames[first:first + _ALTERNATION_BLOCK]:
            track_ms.append(1e3 * _times(partial(tracker.process, frame.left, frame.right, frame.t), 1)[0])
        for k in range(first, first + _ALTERNATION_BLOCK):
            tag_ms.append(1e3 * _times(partial(tag_detect, tag_images[k % len(tag_images)]), 1)[0])
    skip = _warm_up_frames(len(track_ms))
    return np.array(track_ms[skip:]), np.array(tag_ms[skip:])


def apriltag_baseline(frames: int, seed: int = 0) -> tuple[Callable[[np.ndarray], object], list[np.ndarray], float]:
    """AprilTag 3's detector (one thread), the 640x480 grey frames it is timed on, and the fraction it finds the tag in.

    A 52 mm tag36h11 at 1 m, rendered by the simulator through the testbed's RGB
    camera (f = 286 px: the tag is ~15 px wide, where quad_decimate 2 starts to miss it).
    """
    from mmtrack.eval.apriltag import AprilTagBaseline
    from mmtrack.sim.rgb import RgbRenderer, TagPlate
    from mmtrack.sim.testbed import rgb_camera

    camera, _ = rgb_camera()
    renderer = RgbRenderer(camera, (640, 480), TagPlate(tag_size=0.052), seed=seed)
    baseline = AprilTagBaseline(camera, tag_size=0.052, quad_decimate=2.0, threads=1)

    def pose_at(t: float) -> np.ndarray:  # the tag 1 m ahead, drifting slowly so that frames differ
        return se3(so3_exp(np.array([0.2 * np.sin(t), 0.3 * np.cos(0.7 * t), 0.1 * t])),
                   np.array([0.05 * np.sin(t), 0.03 * np.cos(t), 1.0]))

    images = [cv2.cvtColor(renderer.render(pose_at, k / 30.0, k), cv2.COLOR_BGR2GRAY) for k in range(min(frames, 60))]
    found = sum(1 for image in images if baseline.detect(image))
    return baseline.detect, images, found / len(images)


def run_pipelined(rig, bodies, frames: list, config: TrackerConfig, repeat: int = 4) -> list[str]:
    """``Tracker.track`` one-threaded and pipelined on two cores: throughputs, and whether outputs agree bit for bit.

    Throughput is timed from the tenth estimate on, so that the worker
    process's start (an interpreter, the compiled kernels loaded) is not counted
    as tracking; the stream is the scenario's frames ``repeat`` times over, and
    each mode runs twice, in the order one, two, two, one.
    """
    try:
        cores = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
        available = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores, available = None, os.cpu_count() or 1
    cv2.setNumThreads(1)
    from mmtrack.io.sources import StereoFrame

    period = frames[-1].t - frames[0].t + (frames[1].t - frames[0].t)
    stream = [StereoFrame(k, f.t + lap * period, f.left, f.right)
              for lap in range(repeat) for k, f in enumerate(frames, start=lap * len(frames))]
    results: dict[bool, list] = {}
    frames_timed, seconds = {False: 0, True: 0}, {False: 0.0, True: 0.0}
    pulled = False
    # one thread, pipelined, pipelined, one thread: the host's drift over the four runs weighs on both modes alike
    for pipelined in (False, True, True, False):
        tracker = Tracker(rig, bodies, config)
        out, start, end = [], 0.0, 0.0
        for index, estimates in tracker.track(stream, pipelined=pipelined):
            out.append((index, [(e.body, e.t, e.position.tobytes(), e.quaternion.tobytes(), e.covariance.tobytes(),
                                 e.valid) for e in estimates]))
            end = time.perf_counter()
            if len(out) == 10:
                start = end
        if pipelined:
            pulled = pulled or (tracker.frames_pulled or 0) >= len(stream) // 2
        if results.setdefault(pipelined, out) != out:
            results[pipelined] = []  # a mode that does not repeat itself cannot agree with the other
        frames_timed[pipelined] += len(out) - 10
        seconds[pipelined] += end - start
    if cores is not None:
        os.sched_setaffinity(0, set(cores))
    rates = {mode: frames_timed[mode] / seconds[mode] for mode in (False, True)}
    same = bool(results[False]) and results[False] == results[True]
    transfer = "pulled from this process's memory" if pulled else "copied into shared memory"
    return [f"  Tracker.track one thread: {rates[False]:.0f} frames/s; pipelined (detection in a second process, "
            f"{available} cores, frames {transfer}): {rates[True]:.0f} frames/s; outputs "
            f"{'identical bit for bit' if same else 'DIFFER'}"]


def run_generalization_speed(scenes: int = 40, frames: int = 30, first_seed: int = 0) -> list[str]:
    """Per-frame time of the tracker (smoother on, default settings) on generated scenes, one core.

    Each scene's median over its frames after the first three (acquisition);
    grouped by image size and number of bodies, since the targets are stated
    for 640x480 pairs. The p99 is of every such frame of the group's scenes
    pooled: the periodic identity check and re-acquisitions make it.
    """
    from mmtrack.sim.generalization import generate_scenes

    lines = [f"speed on {scenes} generated scenes (seeds {first_seed}-{first_seed + scenes - 1}), {pin_to_one_core()}: "
             "each scene's median ms a frame, end to end with the smoother; p99 of all their frames"]
    groups: dict[str, list[float]] = {}
    pooled: dict[str, list[np.ndarray]] = {}
    for scene in generate_scenes(scenes, frames, first_seed):
        sim_frames = list(render_frames(scene, scene.rig, seed=scene.seed))
        ms = _end_to_end_ms(_warmed(Tracker(scene.rig, scene.bodies, TrackerConfig())), sim_frames, skip=3)
        width, height = scene.rig.image_size
        size = "640x480" if (width, height) == (640, 480) else "larger images"
        bodies = f"{len(scene.bodies)} bod{'y' if len(scene.bodies) == 1 else 'ies'}"
        for key in (f"{size}, {bodies}", "all scenes"):
            groups.setdefault(key, []).append(float(np.median(ms)))
            pooled.setdefault(key, []).append(ms)
    for key in sorted(groups):
        values = np.array(groups[key])
        lines.append(f"  {key:<26s} {len(values):3d} scenes  median {np.median(values):6.3f} ms  90% "
                     f"{np.percentile(values, 90):6.3f}  max {values.max():6.3f}  |  frames p99 "
                     f"{np.percentile(np.concatenate(pooled[key]), 99):6.3f} ms")
    return lines


def _resident_mb() -> float:
    """This process's resident memory now (Linux), else its peak."""
    try:
        with open("/proc/self/status") as status:
            return next(float(line.split()[1]) / 1024 for line in status if line.startswith("VmRSS:"))
    except (OSError, StopIteration):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def soak_scenario(period_s: float = 10.0):
    """The rail and servo moving periodically (one period rendered), so that a stream can loop it seamlessly."""
    from mmtrack.sim.testbed import FPS, PLATE4_MARKERS, Motion, Scenario, plate_body

    phase = 2 * np.pi / period_s
    return Scenario(name="soak", description=f"rail 1.0-1.6 m and servo +-0.25 rad, periodic ({period_s:g} s)",
                    motion=Motion(lambda t: 1.3 + 0.3 * np.sin(phase * t), lambda t: 0.25 * np.sin(2 * phase * t)),
                    frames=int(round(period_s * FPS)), bodies=[plate_body(PLATE4_MARKERS, "plate4")], kind="soak")


def run_soak(minutes: float = 60.0, interval_minutes: float = 10.0, seed: int = 0) -> list[str]:
    """A simulated stream of ``minutes`` at 30 Hz through one tracker, faster than real time.

    One period of a periodic motion is rendered and replayed with the clock
    running on, so the tracker sees one continuous stream. Per interval of
    stream time: ms a frame (median, p99), resident memory, and the filtered
    error against the truth — cost and accuracy must both stay flat. Last, the
    long-running tracker against a fresh one on alternate frames: the host's
    drift over the hour cannot tell the two apart, so this ratio is the tracker's
    own growth.
    """
    from mmtrack.eval.metrics import pose_error

    lines = [f"soak: {minutes:g} min of stream at 30 Hz through one tracker, {pin_to_one_core()}"]
    scenario = soak_scenario()
    rig = paper_rig()
    period = list(render_frames(scenario, rig, seed=seed))
    tracker = Tracker(rig, scenario.bodies, TrackerConfig())
    body = scenario.bodies[0].name
    per_interval = int(round(interval_minutes * 60 * scenario.fps))

    def frame_at(k: int):
        """Frame k of the stream: the period's frame, its time moved on by the laps before it."""
        lap, index = divmod(k, len(period))
        return period[index], period[index].t + lap * len(period) / scenario.fps

    total = int(round(minutes * 60 * scenario.fps))
    ms: list[float] = []
    errors: list[float] = []
    valid, first = 0, (0.0, 0.0)
    for k in range(total):
        frame, t = frame_at(k)
        start = time.perf_counter()
        estimates = tracker.process(frame.left, frame.right, t)
        ms.append(1e3 * (time.perf_counter() - start))
        for e in estimates:
            if e.valid:
                valid += 1
                errors.append(float(np.linalg.norm(pose_error(e.position, e.rotation, frame.truth[body])[:3])))
        if len(ms) == per_interval or k == total - 1:
            rss = _resident_mb()
            values = np.array(ms)
            summary = (float(np.median(values)), rss)
            first = summary if k < per_interval else first
            lines.append(f"  minutes {(k + 1 - len(ms)) / scenario.fps / 60:5.1f}-{(k + 1) / scenario.fps / 60:5.1f}: "
                         f"median {summary[0]:.3f} ms  p99 {np.percentile(values, 99):.3f} ms  RSS {rss:.0f} MB  "
                         f"valid {100 * valid / len(ms):5.1f}%  position RMSE "
                         f"{1e3 * np.sqrt(np.mean(np.square(errors))) if errors else float('nan'):.3f} mm")
            ms, errors, valid = [], [], 0
    last = (float(np.median(values)), rss)
    lines.append(f"  last interval / first: time {last[0] / first[0]:.2f}x, memory +{last[1] - first[1]:.0f} MB")
    # A host's speed drifts over an hour, and that drift shows in the intervals as if the tracker had slowed.
    # Growth of the tracker itself shows here instead: the long-running tracker and a fresh one, timed on
    # alternate frames of the same stream (which of the two goes first swapped each frame), see the same host.
    fresh = Tracker(rig, scenario.bodies, TrackerConfig())
    paired: dict[str, list[float]] = {"long": [], "fresh": []}
    for j in range(_PAIRED_WARM_UP + _PAIRED_FRAMES):
        frame, t = frame_at(total + j)
        for name, which in (("long", tracker), ("fresh", fresh))[:: 1 if j % 2 == 0 else -1]:
            start = time.perf_counter()
            which.process(frame.left, frame.right, t)
            if j >= _PAIRED_WARM_UP:
                paired[name].append(1e3 * (time.perf_counter() - start))
    long_ms, fresh_ms = np.array(paired["long"]), np.array(paired["fresh"])
    ratio = np.median(long_ms) / np.median(fresh_ms)
    lines.append(f"  after {minutes:g} min against a fresh tracker, alternate frames ({_PAIRED_FRAMES}): median "
                 f"{np.median(long_ms):.3f} vs {np.median(fresh_ms):.3f} ms ({ratio:.2f}x), p99 "
                 f"{np.percentile(long_ms, 99):.3f} vs {np.percentile(fresh_ms, 99):.3f} ms")
    return lines


#: the soak's closing comparison: frames a fresh tracker takes to acquire and settle, then frames timed
_PAIRED_WARM_UP = 100
_PAIRED_FRAMES = 1500


#: what `mmtrack bench --accuracy` scores: a sweep, a rail run and the occlusion trial
ACCURACY_SCENARIOS = ["angular-w0.20", "linear-v30", "occlusion"]


def run_accuracy(scenarios: list[str], seed: int = 0, frames: int | None = None,
                 config: TrackerConfig | None = None) -> list[str]:
    """Per-frame, filtered and smoothed RMSE against the simulator's truth, and the mean NEES."""
    from mmtrack.config import SmootherConfig
    from mmtrack.eval.harness import track_frames
    from mmtrack.eval.metrics import nees, rmse_position_rotation

    rig = paper_rig()
    lines = ["accuracy (RMSE against the simulator's exact truth; NEES: 6 is honest)"]
    for name in scenarios:
        scenario = get_scenario(name)
        sim_frames = list(render_frames(scenario, rig, seed=seed, frames=frames))
        body = scenario.bodies[0].name
        runs = {}
        for label, settings in (("per-frame", TrackerConfig(smoother=SmootherConfig(enabled=False))),
                                ("smoother", config or TrackerConfig())):
            tracker = Tracker(rig, scenario.bodies, settings)
            tracker.keep_smoothed()
            runs[label] = track_frames(tracker, sim_frames)
        results = {"per-frame": runs["per-frame"].matched(sim_frames, body),
                   "filtered": runs["smoother"].matched(sim_frames, body),
                   "smoothed": runs["smoother"].matched(sim_frames, body, smoothed=True)}
        lines.append(f"  {name} ({len(sim_frames)} frames)")
        for label, matched in results.items():
            errors = [error for _, _, error in matched]
            scores = [nees(error, e.covariance) for _, e, error in matched]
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
        truth_left = truth_right = T = np.zeros(0)
        for frame in render_frames(scenario, rig, seed=seed):
            T = frame.truth[body.name]
            truth_left, truth_right = marker_image_centres(rig, body.markers, np.asarray(body.normal),
                                                           body.marker_diameter / 2, body.marker_type, T)
            estimates = tracker.process(frame.left, frame.right, frame.t)
            m = tracker.last_measurement
            assert m is not None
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


# --------------------------------------------------------------------------
# detection at the noise limit
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class BlobCell:
    """One cell of the detection grid: a synthetic blob and its camera."""

    diameter: float  # px, the disc's
    contrast: float  # peak grey levels over the background
    read_noise: float
    background: float
    slope: tuple[float, float]  # background gradient, grey levels per px
    blur: tuple[float, float]  # motion over the exposure, px
    shot_noise: float
    psf_sigma: float

    @property
    def in_target(self) -> bool:
        """The issue's target region: blobs >= 2.5 px wide with a contrast of at least 10 noise sigmas."""
        return self.diameter >= 2.5 and self.contrast >= 10 * self.read_noise

    def label(self) -> str:
        return (f"d {self.diameter:5.1f} px  contrast {self.contrast:5.0f}  noise {self.read_noise:3.1f}"
                f"{' +shot' if self.shot_noise else '      '}  bg {self.background:4.0f}  "
                f"blur {np.hypot(*self.blur):4.1f}  psf {self.psf_sigma:.2f}")


def detection_cells(count: int, seed: int = 5) -> list[BlobCell]:
    """A seeded sample of the grid: contrast 20-250, diameters 2-20 px, read noise 1-5, background 0-80, blur."""
    rng = np.random.default_rng(seed)
    cells = []
    for _ in range(count):
        diameter = float(np.exp(rng.uniform(np.log(2.0), np.log(20.0))))
        blur_length = rng.uniform(0.0, diameter) if rng.random() < 0.4 else 0.0
        angle = rng.uniform(0, np.pi)
        cells.append(BlobCell(
            diameter=diameter, contrast=float(np.exp(rng.uniform(np.log(20.0), np.log(250.0)))),
            read_noise=float(rng.uniform(1.0, 5.0)), background=float(rng.uniform(0.0, 80.0)),
            slope=(float(rng.normal(0, 0.03)), float(rng.normal(0, 0.03))),
            blur=(float(blur_length * np.cos(angle)), float(blur_length * np.sin(angle))),
            shot_noise=float(rng.uniform(0.1, 0.5)) if rng.random() < 0.4 else 0.0,
            psf_sigma=float(rng.uniform(0.4, 1.0))))
    return cells


def plain_centroid(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The reference: a plain floor-subtracted centroid (threshold ~11 sigma, floor 3 sigma above the background).

    What a practitioner writes first: one global threshold well clear of the
    noise, and the background plus a floor taken off before weighting.
    """
    from mmtrack.detect import background_and_noise

    background, noise = background_and_noise(image)
    peak = float(image.max()) - background
    floor = background + 3 * noise
    level = background + max(3 * noise, min(11 * noise, 0.5 * peak))
    count, labels = cv2.connectedComponents((image > level).astype(np.uint8))
    centres = []
    for label in range(1, count):
        v, u = np.nonzero(labels == label)
        w = image[v, u].astype(np.float64) - floor
        w = np.maximum(w, 0.0)
        if w.sum() > 0:
            centres.append([(u * w).sum() / w.sum(), (v * w).sum() / w.sum()])
    return np.array(centres).reshape(-1, 2), np.zeros(len(centres))


@dataclass
class CellResult:
    cell: BlobCell
    crb: float  # px per axis
    scatter: dict[str, float]
    bias: dict[str, float]
    sigma_ratio: dict[str, float]
    found: dict[str, float]


def measure_cell(cell: BlobCell, rng: np.random.Generator, positions: int = 4, realisations: int = 30) -> CellResult:
    """Scatter (per-position std), bias (per-position mean error) and reported sigma of each method in one cell."""
    from mmtrack.detect import BlobDetector, DetectorConfig
    from mmtrack.sim.cramer_rao import blob_cramer_rao, expose

    # the blob in a 240 x 240 frame: a detector reads its background and noise off a frame, not a crop
    side = 240
    yy, xx = np.mgrid[0:side, 0:side]
    background = cell.background + cell.slope[0] * (xx - side / 2) + cell.slope[1] * (yy - side / 2)
    methods: dict[str, Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]] = {}
    for name in ("fit", "centroid"):
        detector = BlobDetector(DetectorConfig(method=name))
        methods[name] = partial(_centres_and_sigmas, detector)
    methods["plain"] = plain_centroid
    per: dict[str, list] = {name: [] for name in methods}
    bounds = []
    for _ in range(positions):
        centre = (side / 2 + rng.uniform(-0.5, 0.5), side / 2 + rng.uniform(-0.5, 0.5))
        bound, mean = blob_cramer_rao((side, side), centre, cell.diameter, cell.psf_sigma, cell.contrast, background,
                                      cell.read_noise, cell.shot_noise, cell.blur)
        bounds.append(np.trace(bound) / 2)
        images = [expose(mean, cell.read_noise, cell.shot_noise, rng) for _ in range(realisations)]
        for name, method in methods.items():
            errors, sigmas = [], []
            for image in images:
                uv, sigma = method(image)
                if len(uv) == 0:
                    continue
                nearest = int(np.argmin(np.linalg.norm(uv - centre, axis=1)))
                if np.linalg.norm(uv[nearest] - centre) < 2.0:
                    errors.append(uv[nearest] - centre)
                    sigmas.append(sigma[nearest])
            per[name].append((np.array(errors).reshape(-1, 2), np.array(sigmas)))
    crb = float(np.sqrt(np.mean(bounds)))
    scatter, bias, sigma_ratio, found = {}, {}, {}, {}
    for name, runs in per.items():
        variances = [e.var(axis=0).mean() for e, _ in runs if len(e) > 3]
        means = [np.mean(e.mean(axis=0) ** 2) for e, _ in runs if len(e) > 3]
        scatter[name] = float(np.sqrt(np.mean(variances))) if variances else float("nan")
        bias[name] = float(np.sqrt(np.mean(means))) if means else float("nan")
        reported = np.concatenate([s for _, s in runs]) if runs else np.zeros(0)
        sigma_ratio[name] = float(np.sqrt(np.mean(reported**2)) / scatter[name]) if len(reported) else float("nan")
        found[name] = float(sum(len(e) for e, _ in runs) / (positions * realisations))
    return CellResult(cell, crb, scatter, bias, sigma_ratio, found)


def detection_timing(frames: int = 60) -> list[str]:
    """Median time to detect one 640x480 image of the occlusion scenario (one core), per method."""
    from mmtrack.detect import BlobDetector, DetectorConfig

    scenario = get_scenario("occlusion")
    images = [f.left for f in render_frames(scenario, paper_rig(), seed=1, frames=frames)]
    lines = []
    for name in ("fit", "centroid", "paper"):
        detector = BlobDetector(DetectorConfig(method=name))
        detector.detect(images[0])
        ms = 1e3 * np.array([_times(partial(detector.detect, image), 1)[0] for image in images])
        lines.append(StageTiming(f"detect one 640x480 image ({name})", ms).line())
    return lines


def _centres_and_sigmas(detector: BlobDetector, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    blobs = detector.detect(image)
    return blobs.uv, blobs.sigma


def run_detection(cells: int = 150, seed: int = 5) -> list[str]:
    """The detection grid: scatter / CRB, bias and reported sigma / scatter per cell, then the summary."""
    lines = [f"detection at the noise limit: {cells} cells of a seeded grid (contrast 20-250, diameter 2-20 px, "
             f"read noise 1-5, background 0-80 with a gradient, motion blur, shot noise), 4 positions x 30 frames",
             f"  {pin_to_one_core()}",
             "  per cell: the Cramer-Rao bound per axis, then for the fit, our centroid and a plain floor-subtracted "
             "centroid: scatter/CRB; for the fit its bias and reported sigma / scatter"]
    rng = np.random.default_rng(seed)
    results = [measure_cell(cell, rng) for cell in detection_cells(cells, seed)]
    for r in sorted(results, key=lambda r: (r.cell.diameter, r.cell.contrast)):
        lines.append(f"  {r.cell.label()}  CRB {r.crb:.4f}  fit {r.scatter['fit'] / r.crb:5.2f}  "
                     f"centroid {r.scatter['centroid'] / r.crb:5.2f}  plain {r.scatter['plain'] / r.crb:5.2f}  |  "
                     f"fit bias {r.bias['fit']:.4f}  sigma/scatter {r.sigma_ratio['fit']:4.2f}  "
                     f"found {100 * r.found['fit']:3.0f}%{'' if r.cell.in_target else '  (outside the target region)'}")
    target = [r for r in results if r.cell.in_target and r.found["fit"] > 0.9]
    efficiency = np.array([r.scatter["fit"] / r.crb for r in target])
    ratio = np.array([r.sigma_ratio["fit"] for r in target])
    worse = sum(1 for r in target if r.scatter["fit"] > r.scatter["plain"])
    blurred = np.array([np.hypot(*r.cell.blur) > 0 for r in target])
    lines.append(f"  target region (>= 2.5 px wide, contrast >= 10 sigma): {len(target)} cells")
    for label, mask in (("all", np.ones(len(target), bool)), ("no motion blur", ~blurred), ("motion blur", blurred)):
        if mask.any():
            lines.append(f"    {label:<15s} scatter/CRB median {np.median(efficiency[mask]):.2f}  90% "
                         f"{np.percentile(efficiency[mask], 90):.2f}  max {efficiency[mask].max():.2f}  "
                         f"<= 1.3 in {np.mean(efficiency[mask] <= 1.3) * 100:.0f}%  |  sigma/scatter median "
                         f"{np.median(ratio[mask]):.2f}  in 0.8-1.25 in "
                         f"{np.mean((ratio[mask] >= 0.8) & (ratio[mask] <= 1.25)) * 100:.0f}%")
    lines.append(f"    fit worse than the plain centroid in {worse} of {len(target)} cells; "
                 f"found in every frame of {sum(1 for r in results if r.found['fit'] > 0.99)} of {len(results)} cells")
    lines += detection_timing()
    return lines


def run_live(seconds: float = 20.0, seed: int = 0, publish: bool = True) -> list[str]:
    """Capture-to-publish latency on the camera double: a stereo pair at 30 fps, one body of 4 markers.

    Two :class:`~mmtrack.io.capture.RecordingCamera` threads play one period of
    the soak scenario's periodic motion on a loop, at its real rate, into the
    live source (queues, stamps, pairing); each pair is tracked and its poses
    published on ROS 2 (DDS, nobody subscribed). Latency is from the pair's
    capture stamp to the return of the publisher's write. Capture threads,
    tracker and publisher share the process (and with ``run_speed`` before
    it, one core): what a small robot computer gives them.
    """
    from mmtrack.config import CameraConfig, PublishConfig
    from mmtrack.io.capture import LiveStereoSource, RecordingCamera

    scenario = soak_scenario()
    rig = paper_rig()
    # a run shorter than the motion's period needs only its own frames (a partial period would not loop)
    period = list(render_frames(scenario, rig, seed=seed, frames=min(scenario.frames,
                                                                     int(np.ceil(seconds * scenario.fps)))))
    tracker = _warmed(Tracker(rig, scenario.bodies, TrackerConfig()))  # as `mmtrack track` starts a live run
    publisher = None
    if publish:  # before the cameras start, as `mmtrack track` opens it: DDS takes ~0.3 s to start
        from mmtrack.io.publish import Ros2Publisher

        publisher = Ros2Publisher([b.name for b in scenario.bodies], PublishConfig(wait_for_subscribers=0.0))
    laps = int(np.ceil(seconds * scenario.fps / len(period))) if len(period) == scenario.frames else 1
    stamps = np.arange(laps * len(period)) / scenario.fps
    start = time.monotonic() + 0.1
    left = RecordingCamera([f.left for f in period] * laps, stamps, name="left", start=start)
    right = RecordingCamera([f.right for f in period] * laps, stamps, name="right", start=start)
    source = LiveStereoSource(left, right, CameraConfig(fps=scenario.fps), rig.image_size)
    latency, valid = [], 0
    try:
        for _, estimates in tracker.track(source):
            if publisher is not None:
                publisher.write(estimates)
            assert tracker.last_measurement is not None
            latency.append(1e3 * (time.monotonic() - tracker.last_measurement.t))
            valid += sum(e.valid for e in estimates)
    finally:
        if publisher is not None:
            publisher.close()
    ms = np.array(latency)
    return [f"live: {seconds:g} s at {scenario.fps:g} fps from the camera double, one body of 4 markers, "
            f"{'published on ROS 2 (DDS)' if publish else 'not published'}",
            f"  capture to publish: p50 {np.median(ms):.2f} ms  p99 {np.percentile(ms, 99):.2f} ms  "
            f"max {ms.max():.2f} ms (pair {int(np.argmax(ms))}) over {len(ms)} pairs "
            f"({100 * valid / max(len(ms), 1):.1f}% valid)",
            f"  {source.stats.summary()}"]
