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

import csv
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mmtrack.config import IdentificationConfig, PoseConfig, SmootherConfig, TrackerConfig, load_config
from mmtrack.detect import DetectorConfig
from mmtrack.errors import need
from mmtrack.eval.apriltag import AprilTagBaseline
from mmtrack.eval.metrics import quaternion_angles
from mmtrack.eval.sync import estimate_clock_offset, relative_truth
from mmtrack.geometry import quaternion_xyzw, se3, se3_inverse
from mmtrack.io.poses import PoseTrack
from mmtrack.match import MatcherConfig
from mmtrack.sim.record import MOCAP_RATE, mocap_stream, render_frames
from mmtrack.sim.testbed import (
    ANGULAR_SPEEDS,
    LINEAR_SPEEDS_CM,
    STATIC_DISTANCES,
    STATIC_YAWS,
    T_A_L,
    T_A_M,
    T_B_P,
    Scenario,
    get_scenario,
    paper_rig,
    rgb_camera,
)
from mmtrack.tracker import Tracker

PAPER_TABLES = Path(__file__).resolve().parents[1] / "data" / "paper_tables.csv"
TESTBED_CONFIG = Path(__file__).resolve().parents[1] / "data" / "tracker-testbed.yaml"
SYSTEMS = ("apriltag", "paper", "mmtrack")
CLOCK_OFFSET = 0.007


@dataclass
class TrialResult:
    """One trial, one system: its estimates beside the interpolated truth."""

    system: str
    frames: int
    t: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray
    truth_position: np.ndarray
    truth_quaternion: np.ndarray

    @property
    def detection_rate(self) -> float:
        return len(self.t) / max(self.frames, 1)

    @property
    def p_rmse(self) -> float:
        if len(self.t) == 0:
            return float("nan")
        return float(np.sqrt(np.mean(np.sum((self.position - self.truth_position) ** 2, axis=1))))


@dataclass
class Condition:
    """One row of a table: a scenario and its repetitions."""

    table: str
    key: dict
    scenario: str
    results: dict[str, list[TrialResult]] = field(default_factory=dict)
    clock_offsets: list[float] = field(default_factory=list)

    def row(self, system: str) -> dict:
        trials = self.results.get(system, [])
        frames = sum(r.frames for r in trials)
        detected = [r for r in trials if len(r.t)]
        out = {"system": system, **self.key, "detection_rate": sum(len(r.t) for r in trials) / max(frames, 1),
               "samples": sum(len(r.t) for r in trials)}
        if not detected:
            return out
        error = np.vstack([r.position - r.truth_position for r in detected]) * 100.0
        angles = np.concatenate([quaternion_angles(r.truth_quaternion, r.quaternion) for r in detected])
        out.update({
            "p_rmse_cm": 100.0 * float(np.mean([r.p_rmse for r in detected])),
            "x_cm": float(error[:, 0].mean()), "x_sd": float(error[:, 0].std()),
            "y_cm": float(error[:, 1].mean()), "y_sd": float(error[:, 1].std()),
            "z_cm": float(error[:, 2].mean()), "z_sd": float(error[:, 2].std()),
            "q_err": float(angles.mean()), "q_err_sd": float(angles.std()),
            "geodesic": float(2 * angles.mean()),
        })
        return out


def paper_pipeline_config() -> TrackerConfig:
    """The paper's method: ellipse-fit detection, Algorithm 1, iterative LS, identification by distances, Arun's
    pose; per frame."""
    return TrackerConfig(detection=DetectorConfig(method="paper", threshold="auto"),
                         matching=MatcherConfig(method="paper"),
                         identification=IdentificationConfig(method="distances"), pose=PoseConfig(refine=False),
                         smoother=SmootherConfig(enabled=False))


def _mocap_tracks(scenario: Scenario, seed: int, frames: int | None = None) -> tuple[PoseTrack, PoseTrack]:
    mocap_t, streams = mocap_stream(scenario, seed=seed, clock_offset=CLOCK_OFFSET, frames=frames)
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
    offset = CLOCK_OFFSET
    if scenario.kind != "static":
        offset = clock_offset_from(smoothed, camera_body, target, T_L_M, T_P_B, default=CLOCK_OFFSET)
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


# ------------------------------------------------------------------------------
# tables
# ------------------------------------------------------------------------------
def read_paper_tables(path: Path = PAPER_TABLES) -> list[dict]:
    with path.open(encoding="utf-8") as handle:
        lines = [line for line in handle if not line.startswith("#")]
    return list(csv.DictReader(lines))


def _paper_row(paper: list[dict], table: str, system: str, key: dict) -> dict | None:
    for row in paper:
        if row["table"] != table or row["system"] != system:
            continue
        if table in ("I", "II"):
            # the paper rounds the distances to one decimal (1.34 -> 1.3)
            if abs(float(row["d_m"]) - key["d_m"]) < 0.06 and abs(float(row["a_rad"]) - key["a_rad"]) < 1e-6:
                return row
        elif float(row["vel"]) == float(key["vel"]):
            return row
    return None


def _cell(value: float | None, paper: str | None, digits: int = 2, spread: float | None = None,
          paper_spread: str | None = None) -> str:
    if value is None or not np.isfinite(value):
        ours = "n/a"
    else:
        ours = f"{value:.{digits}f}" + (f" ± {spread:.{digits}f}" if spread is not None else "")
    theirs = "—" if not paper else paper + (f" ± {paper_spread}" if paper_spread else "")
    return f"{ours} ({theirs})"


def _detected(row: dict) -> bool:
    return "p_rmse_cm" in row


def write_tables(rows: list[Condition], out: Path) -> None:
    paper = read_paper_tables()
    markdown = ["# Tables I–IV regenerated in simulation",
                "",
                "Each cell: **ours** (the paper's figure). Positions in cm, angles in rad; x, y, z are the mean error",
                "± its standard deviation; q_err is the paper's mean arccos|q1·q2| (half the rotation angle).",
                "Where a system detected nothing the cell says so with its detection rate.", ""]
    csv_rows = []
    specs = [("I", "static", "apriltag", "Table I — AprilTag, static trials"),
             ("II", "static", "mmtrack", "Table II — Mobile MoCap (mmtrack), static trials"),
             ("II-p", "static", "paper", "Table II-p — the paper's own pipeline re-implemented, static trials")]
    for label, kind, system, title in specs:
        paper_system = "apriltag" if system == "apriltag" else "mobile_mocap"
        paper_table = "I" if system == "apriltag" else "II"
        markdown += [f"## {title}", "", "| d (m) | a (rad) | p_rmse (cm) | x (cm) | y (cm) | z (cm) | q_err (rad) |"
                     " detected |", "|---|---|---|---|---|---|---|---|"]
        for condition in (c for c in rows if c.table == kind):
            row = condition.row(system)
            ref = _paper_row(paper, paper_table, paper_system, condition.key) or {}
            csv_rows.append({"table": label, **row, **{f"paper_{k}": v for k, v in ref.items()
                                                       if k not in ("table", "system", "d_m", "a_rad", "vel")}})
            rate = f"{100 * row['detection_rate']:.0f} %"
            if not _detected(row):
                markdown.append(f"| {condition.key['d_m']} | {condition.key['a_rad']} | not detected "
                                f"({ref.get('p_rmse_cm', '—')}) | | | | | {rate} |")
                continue
            axes = [_cell(row[f"{a}_cm"], ref.get(f"{a}_cm"), spread=row[f"{a}_sd"], paper_spread=ref.get(f"{a}_sd"))
                    for a in "xyz"]
            markdown.append(f"| {condition.key['d_m']} | {condition.key['a_rad']} | "
                            f"{_cell(row['p_rmse_cm'], ref.get('p_rmse_cm'))} | {' | '.join(axes)} | "
                            f"{_cell(row['q_err'], ref.get('q_err'), digits=3)} | {rate} |")
        markdown.append("")
    for label, kind, unit in (("III", "angular", "a_vel (rad/s)"), ("IV", "linear", "l_vel (cm/s)")):
        title = "Dynamic angular velocity trials" if kind == "angular" else "Dynamic linear velocity trials"
        header = (f"| {unit} | AprilTag p_rmse (cm) | AprilTag q_err (rad) | mmtrack p_rmse (cm) | mmtrack q_err (rad) "
                  "| paper pipeline p_rmse (cm) | paper pipeline q_err (rad) | detected (AprilTag / mmtrack / paper) "
                  "| clock offset found (ms) |")
        markdown += [f"## Table {label} — {title}", "", header, "|---|---|---|---|---|---|---|---|---|"]
        for condition in (c for c in rows if c.table == kind):
            cells, rates = [], []
            for system in ("apriltag", "mmtrack", "paper"):
                row = condition.row(system)
                paper_system = "apriltag" if system == "apriltag" else "mobile_mocap"
                ref = _paper_row(paper, label, paper_system, condition.key) or {}
                if system == "paper":
                    ref = {}  # the paper's figures are its own system's: compared under mmtrack
                csv_rows.append({"table": label, **row, **{f"paper_{k}": v for k, v in ref.items()
                                                           if k not in ("table", "system", "d_m", "a_rad", "vel")}})
                rates.append(f"{100 * row['detection_rate']:.0f} %")
                if not _detected(row):
                    cells += [f"not detected ({ref.get('p_rmse_cm', '—')})", f"— ({ref.get('q_err', '—')})"]
                    continue
                cells += [_cell(row["p_rmse_cm"], ref.get("p_rmse_cm")),
                          _cell(row["q_err"], ref.get("q_err"), digits=3, spread=row["q_err_sd"],
                                paper_spread=ref.get("q_err_sd"))]
            offsets = 1e3 * np.array(condition.clock_offsets)
            markdown.append(f"| {condition.key['vel']} | " + " | ".join(cells) + f" | {' / '.join(rates)} | "
                            f"{offsets.mean():.1f} (true {1e3 * CLOCK_OFFSET:.0f}) |")
        markdown.append("")
    (out / "tables.md").write_text("\n".join(markdown), encoding="utf-8")
    columns = sorted({k for r in csv_rows for k in r}, key=lambda k: (k != "table", k != "system", k))
    with (out / "tables.csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        writer.writerows(csv_rows)


# ------------------------------------------------------------------------------
# figures
# ------------------------------------------------------------------------------
def write_figures(rows: list[Condition], out: Path) -> None:
    need("matplotlib", "eval", "the experiment's figures")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"apriltag": "tab:red", "paper": "tab:orange", "mmtrack": "tab:blue"}
    static = [c for c in rows if c.table == "static"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for system in SYSTEMS:
        for yaw, style in zip(STATIC_YAWS, ("-", "--", ":"), strict=True):
            cs = [c for c in static if c.key["a_rad"] == yaw]
            d = [c.key["d_m"] for c in cs]
            p = [c.row(system).get("p_rmse_cm", np.nan) for c in cs]
            q = [c.row(system).get("q_err", np.nan) for c in cs]
            axes[0].plot(d, p, style, marker="o", color=colours[system], label=f"{system}, a={yaw}")
            axes[1].plot(d, q, style, marker="o", color=colours[system])
    axes[0].set(xlabel="distance (m)", ylabel="p_rmse (cm)", yscale="log", title="static: error vs distance and angle")
    axes[1].set(xlabel="distance (m)", ylabel="q_err (rad)", yscale="log", title="static: rotation error")
    axes[0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "error_vs_distance.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, kind, unit in ((axes[0], "angular", "rad/s"), (axes[1], "linear", "cm/s")):
        cs = [c for c in rows if c.table == kind]
        for system in SYSTEMS:
            ax.plot([c.key["vel"] for c in cs], [c.row(system).get("p_rmse_cm", np.nan) for c in cs], marker="o",
                    color=colours[system], label=system)
        ax.set(xlabel=f"velocity ({unit})", ylabel="p_rmse (cm)", yscale="log", title=f"{kind} trials")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "error_vs_velocity.png", dpi=120)
    plt.close(fig)

    _write_boxplots(rows, out, colours, plt)


#: what each trial type's boxes are grouped by, and how a group is labelled
_GROUPS = {"static": ("d_m", "distance (m)", "{:.2f}"), "angular": ("vel", "angular velocity (rad/s)", "{:.2f}"),
           "linear": ("vel", "linear velocity (cm/s)", "{:g}")}
_LABELS = {"apriltag": "AprilTag 3", "paper": "the paper's pipeline", "mmtrack": "mmtrack"}


def _write_boxplots(rows: list[Condition], out: Path, colours: dict[str, str], plt) -> None:
    """The paper's box plots: per-trial RMSE, position (cm) and rotation (rad), one panel per trial type.

    A box is one system at one condition (static trials pooled over the servo angles), over its trials'
    RMSEs (one per repetition); the systems sit side by side in each group, coloured as the legend says.
    """
    from matplotlib.patches import Patch

    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharey="row")
    width = 0.8 / len(SYSTEMS)
    for column, (table, (key, xlabel, fmt)) in enumerate(_GROUPS.items()):
        conditions_here = [c for c in rows if c.table == table]
        groups = sorted({c.key[key] for c in conditions_here})
        for row, metric in enumerate(("position", "rotation")):
            ax = axes[row, column]
            for k, system in enumerate(SYSTEMS):
                data, positions = [], []
                for g, value in enumerate(groups):
                    trials = [r for c in conditions_here if c.key[key] == value for r in c.results.get(system, [])
                              if len(r.t)]
                    rmse = [100 * r.p_rmse if metric == "position" else _rotation_rmse(r) for r in trials]
                    if rmse:
                        data.append(rmse)
                        positions.append(g + (k - (len(SYSTEMS) - 1) / 2) * width)
                if data:
                    boxes = ax.boxplot(data, positions=positions, widths=0.9 * width, patch_artist=True,
                                       showfliers=True, flierprops={"markersize": 3})
                    for patch in boxes["boxes"]:
                        patch.set(facecolor=colours[system], alpha=0.85)
                    for median in boxes["medians"]:
                        median.set_color("black")
                    for x, values in zip(positions, data, strict=True):  # the trials themselves (one when --quick)
                        ax.plot(np.full(len(values), x), values, ".", color=colours[system], markersize=4,
                                markeredgecolor="black", markeredgewidth=0.3)
            ax.set_xticks(range(len(groups)), [fmt.format(v) for v in groups], fontsize=9)
            ax.set_yscale("log")
            ax.grid(True, axis="y", which="both", alpha=0.3)
            if row == 0:
                ax.set_title(f"{table} trials", fontsize=11)
            if row == 1:
                ax.set_xlabel(xlabel)
            if column == 0:
                ax.set_ylabel("position RMSE (cm)" if metric == "position" else "rotation RMSE (rad)")
    handles = [Patch(facecolor=colours[s], label=_LABELS[s]) for s in SYSTEMS]
    fig.legend(handles=handles, loc="upper center", ncol=len(SYSTEMS), frameon=False, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(out / "boxplots.png", dpi=120)
    plt.close(fig)


def _rotation_rmse(result: TrialResult) -> float:
    """RMS geodesic angle of one trial, radians."""
    return float(np.sqrt(np.mean((2 * quaternion_angles(result.truth_quaternion, result.quaternion)) ** 2)))


def stderr_progress(message: str) -> None:
    if sys.stderr.isatty():
        sys.stderr.write("\r" + message[:120].ljust(120))
    else:
        sys.stderr.write(message + "\n")
    sys.stderr.flush()
