"""The paper's comparison, regenerated: its trials through AprilTag and through mmtrack, Tables I–IV.

Each trial of the testbed (the simulator's scenarios) is rendered — the NIR
pair and the RGB camera — with the 120 Hz mocap stream as the paper's
OptiTrack gave it (its own world frame, its own clock 7 ms off, sub-millimetre
noise). Three systems see it:

* ``apriltag``: the AprilTag 3 library on the RGB frames, pose from undistorted corners (IPPE);
* ``paper``: the paper's pipeline re-implemented — threshold/Canny/ellipse
  detection, Algorithm 1, iterative-LS triangulation, Arun's pose, no smoother;
* ``mmtrack``: this project's default tracker (sub-pixel detection, epipolar
  matching, GTSAM smoother; the testbed's motion model).

Ground truth for each estimate is the mocap's ``T_W_M^-1 T_W_P`` interpolated
(linear/SLERP) at the estimate's time plus the clock offset, taken into the
tracked frames by the fixed ``T_L_M`` and ``T_P_B`` (known in simulation). The
clock offset is estimated on the dynamic trials from mmtrack's estimates and
applied to all systems. Metrics per condition as the paper's tables:
``p_rmse`` averaged over repetitions, per-axis mean ± std of the error over
all samples, ``q_err`` (mean of arccos|q1.q2|), and the detection rate.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mmtrack.config import IdentificationConfig, PoseConfig, SmootherConfig, TrackerConfig, load_config
from mmtrack.detect import DetectorConfig
from mmtrack.eval.apriltag import AprilTagBaseline
from mmtrack.eval.figures import write_figures
from mmtrack.eval.results import SYSTEMS, Condition, TrialResult
from mmtrack.eval.sync import estimate_clock_offset, relative_truth
from mmtrack.eval.tables import write_tables
from mmtrack.geometry import quaternion_xyzw, se3, se3_inverse
from mmtrack.io.poses import PoseTrack
from mmtrack.match import MatcherConfig
from mmtrack.sim.record import MOCAP_CLOCK_OFFSET, MOCAP_RATE, mocap_stream, render_frames
from mmtrack.sim.testbed import (
    ANGULAR_SPEEDS,
    LINEAR_SPEEDS_CM,
    STATIC_DISTANCES,
    STATIC_YAWS,
    T_A_L,
    T_A_M,
    T_B_P,
    TESTBED_CONFIG,
    Scenario,
    get_scenario,
    paper_rig,
    rgb_camera,
)
from mmtrack.tracker import Tracker


def paper_pipeline_config() -> TrackerConfig:
    """The paper's method: ellipse-fit detection, Algorithm 1, iterative LS, identification by distances, Arun's
    pose; per frame."""
    return TrackerConfig(detection=DetectorConfig(method="paper", threshold="auto"),
                         matching=MatcherConfig(method="paper"),
                         identification=IdentificationConfig(method="distances"), pose=PoseConfig(refine=False),
                         smoother=SmootherConfig(enabled=False))


def _mocap_tracks(scenario: Scenario, seed: int, frames: int | None = None) -> tuple[PoseTrack, PoseTrack]:
    mocap_t, streams = mocap_stream(scenario, seed=seed, clock_offset=MOCAP_CLOCK_OFFSET, frames=frames)
    body = scenario.bodies[0].name
    tracks = {name: PoseTrack(name, mocap_t, p, q, np.ones(len(mocap_t), dtype=bool)) for name, (p, q) in
              streams.items()}
    return tracks["assembly"], tracks[body]


def run_trial(scenario: Scenario, seed: int, frames: int | None = None) -> tuple[dict[str, TrialResult], float]:
    """All systems on one rendered trial; returns their results and the clock offset found."""
    rig = paper_rig()
    camera, T_left_rgb = rgb_camera()
    apriltag = AprilTagBaseline(camera, tag_size=scenario.tag_plate().tag_size, threads=2)
    trackers = {"paper": Tracker(rig, scenario.bodies, paper_pipeline_config()),
                "mmtrack": Tracker(rig, scenario.bodies, load_config(TESTBED_CONFIG))}
    trackers["mmtrack"].keep_smoothed()
    body = scenario.bodies[0].name
    estimates: dict[str, list] = {name: [] for name in SYSTEMS}
    smoothed: list = []  # mmtrack's lag-delayed estimates: no filter lag, so they fix the clock offset
    count = 0
    for frame in render_frames(scenario, rig, seed=seed, frames=frames, rgb=True):
        count += 1
        assert frame.rgb is not None  # rendered with rgb=True
        tags = [tag for tag in apriltag.detect(frame.rgb) if tag.tag_id == scenario.tag_plate().tag_id]
        if tags:
            T = T_left_rgb @ se3(tags[0].R, tags[0].t)  # the tag frame is the plate's body frame
            estimates["apriltag"].append((frame.t, T[:3, 3], quaternion_xyzw(T[:3, :3])))
        for name, tracker in trackers.items():
            for e in tracker.process(frame.left, frame.right, frame.t):
                if e.body == body and e.valid:
                    estimates[name].append((e.t, e.position, e.quaternion))
            if name == "mmtrack":
                smoothed += [(e.t, e.position, e.quaternion) for e in tracker.smoothed if e.body == body]
    smoothed += [(e.t, e.position, e.quaternion) for e in trackers["mmtrack"].finish() if e.body == body]
    camera_body, target = _mocap_tracks(scenario, seed, frames)
    T_L_M, T_P_B = se3_inverse(T_A_L) @ T_A_M, se3_inverse(T_B_P)
    offset = MOCAP_CLOCK_OFFSET
    if scenario.kind != "static":
        offset = clock_offset_from(smoothed, camera_body, target, T_L_M, T_P_B, default=MOCAP_CLOCK_OFFSET)
    results = {name: result_against_mocap(name, estimates[name], count, camera_body, target, T_L_M, T_P_B, offset)
               for name in SYSTEMS}
    return results, offset


def _as_track(body: str, rows: list) -> PoseTrack:
    """(t, position, quaternion) rows as a track, in time order."""
    rows = sorted(rows, key=lambda row: row[0])
    if not rows:
        return PoseTrack(body, np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0, dtype=bool))
    return PoseTrack(body, np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
                     np.array([r[2] for r in rows]), np.ones(len(rows), dtype=bool))


def clock_offset_from(smoothed: list, camera_body: PoseTrack, target: PoseTrack, T_L_M: np.ndarray,
                      T_P_B: np.ndarray, default: float) -> float:
    """The mocap's clock minus the cameras', found from the tracker's lag-free (smoothed) poses of a moving
    trial; ``default`` when there are too few of them."""
    reference = _as_track(target.body, smoothed)
    if len(reference) <= 10:
        return default
    samples = relative_truth(camera_body, target, T_L_M, T_P_B, camera_body.t, clock_offset=0.0)
    return estimate_clock_offset(reference, samples)


def result_against_mocap(system: str, rows: list, frames: int, camera_body: PoseTrack, target: PoseTrack,
                         T_L_M: np.ndarray, T_P_B: np.ndarray, offset: float) -> TrialResult:
    """One system's estimates beside the mocap's truth at their times (``T_L_B = T_L_M T_W_M^-1 T_W_P T_P_B``)."""
    track = _as_track(target.body, rows)
    truth = relative_truth(camera_body, target, T_L_M, T_P_B, track.t, clock_offset=offset,
                           max_gap=2.5 / MOCAP_RATE) if len(track) else track
    keep = truth.valid if len(track) else np.zeros(0, dtype=bool)
    return TrialResult(system, frames, track.t[keep], track.position[keep], track.quaternion[keep],
                       truth.position[keep], truth.quaternion[keep])


def conditions(repetitions: dict[str, int]) -> list[Condition]:
    out = []
    for d in STATIC_DISTANCES:
        for a in STATIC_YAWS:
            out.append(Condition("static", {"d_m": d, "a_rad": a}, f"static-d{d:.2f}-a{a:+.2f}"))
    for w in ANGULAR_SPEEDS:
        out.append(Condition("angular", {"vel": w}, f"angular-w{w:.2f}"))
    for v in LINEAR_SPEEDS_CM:
        out.append(Condition("linear", {"vel": v}, f"linear-v{v}"))
    for c in out:
        c.key["repetitions"] = repetitions[c.table]
    return out


class RemainingTime:
    """Seconds left in a run of trials of several kinds, from what each kind has cost so far.

    One average over all trials misleads (it said 10 s with 56 s to go): a sweep costs five times a static
    trial, and much of a trial's cost is fixed (its tracker, its mocap stream, its AprilTag pass) whatever
    its frame count. So each kind gets its own cost, ``seconds = a + b frames``, fitted to that kind's
    finished trials (in proportion to frames until their frame counts differ); the run's first trial,
    which pays for compiling and caching, is left out once its kind has another. The run interleaves the
    kinds, so every kind is costed after a few trials; one not yet run is costed as the mean of the others.
    """

    def __init__(self, pending: list[tuple[str, int]]) -> None:
        """``pending``: (kind, frames) of every trial to run."""
        self.trials_left: dict[str, int] = {}
        self.frames_left: dict[str, int] = {}
        for kind, frames in pending:
            self.trials_left[kind] = self.trials_left.get(kind, 0) + 1
            self.frames_left[kind] = self.frames_left.get(kind, 0) + frames
        self.finished: dict[str, list[tuple[int, float]]] = {kind: [] for kind in self.trials_left}
        self._first: str | None = None

    def done(self, kind: str, frames: int, seconds: float) -> None:
        self.trials_left[kind] -= 1
        self.frames_left[kind] -= frames
        self.finished[kind].append((frames, seconds))
        if self._first is None:
            self._first = kind

    def _cost(self, kind: str) -> tuple[float, float] | None:
        """(a, b) of ``seconds = a + b frames`` for this kind, from its finished trials."""
        samples = self.finished[kind]
        if kind == self._first and len(samples) > 1:
            samples = samples[1:]
        if not samples:
            return None
        frames = np.array([f for f, _ in samples], dtype=np.float64)
        seconds = np.array([t for _, t in samples])
        if np.ptp(frames) > 0:
            b, a = np.polyfit(frames, seconds, 1)
            if a >= 0 and b >= 0:
                return float(a), float(b)
        return 0.0, float(seconds.mean()) / max(float(frames.mean()), 1.0)  # proportional to frames

    def seconds_left(self) -> float:
        costs = {kind: self._cost(kind) for kind in self.finished}
        known = {kind: cost for kind, cost in costs.items() if cost is not None}
        if not known:
            return float("nan")
        mean_a = float(np.mean([a for a, _ in known.values()]))
        mean_b = float(np.mean([b for _, b in known.values()]))
        return sum(self.trials_left[kind] * known.get(kind, (mean_a, mean_b))[0]
                   + self.frames_left[kind] * known.get(kind, (mean_a, mean_b))[1] for kind in self.finished)


def _interleaved(jobs_by_kind: dict[str, list]) -> list:
    """One job of each kind in turn until all are taken (each kind keeps its own order)."""
    queues = [list(jobs) for jobs in jobs_by_kind.values()]
    out = []
    while any(queues):
        for queue in queues:
            if queue:
                out.append(queue.pop(0))
    return out


#: repetitions of each kind of trial, and the frames each is capped at (None: the whole trial)
PRESETS: dict[str, tuple[dict[str, int], dict[str, int | None]]] = {
    "paper": ({"static": 30, "angular": 30, "linear": 5}, {"static": None, "angular": None, "linear": None}),
    "quick": ({"static": 1, "angular": 1, "linear": 1}, {"static": 15, "angular": 75, "linear": 75}),
}


def run_experiment(out: Path, repetitions: dict[str, int], frame_cap: dict[str, int | None],
                   progress: Callable[[str], None] | None = None,
                   clock: Callable[[], float] = time.perf_counter) -> list[Condition]:
    """Every trial of every condition; the kinds are interleaved (the tables do not depend on the order: each
    trial has its own seed, and each condition keeps its repetitions in order)."""
    out.mkdir(parents=True, exist_ok=True)
    rows = conditions(repetitions)
    jobs_by_kind: dict[str, list] = {}
    for condition in rows:
        scenario = get_scenario(condition.scenario)
        cap = frame_cap[condition.table]
        frames = scenario.frames if cap is None else min(scenario.frames, cap)
        for repetition in range(condition.key["repetitions"]):
            jobs_by_kind.setdefault(condition.table, []).append((condition, scenario, repetition, frames))
    jobs = _interleaved(jobs_by_kind)
    remaining = RemainingTime([(condition.table, frames) for condition, _, _, frames in jobs])
    start = clock()
    for done, (condition, scenario, repetition, frames) in enumerate(jobs, start=1):
        began = clock()
        results, offset = run_trial(scenario, seed=1000 * repetition + 17, frames=frame_cap[condition.table])
        remaining.done(condition.table, frames, clock() - began)
        condition.clock_offsets.append(offset)
        for name, result in results.items():
            condition.results.setdefault(name, []).append(result)
        if progress is not None:
            progress(f"[{done}/{len(jobs)}] {condition.scenario} rep {repetition + 1}  "
                     f"{clock() - start:.0f} s elapsed, ~{remaining.seconds_left():.0f} s to go")
    write_tables(rows, out)
    write_figures(rows, out)
    return rows


def stderr_progress(message: str) -> None:
    if sys.stderr.isatty():
        sys.stderr.write("\r" + message[:120].ljust(120))
    else:
        sys.stderr.write(message + "\n")
    sys.stderr.flush()
