"""Metrics, time synchronisation, frame alignment, ground-truth files and the AprilTag baseline."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mmtrack.eval.apriltag import AprilTagBaseline
from mmtrack.eval.metrics import geodesic_angle, p_rmse, q_err, relative_pose_errors, summarize
from mmtrack.eval.sync import (
    as_matrices,
    estimate_clock_offset,
    from_matrices,
    hand_eye,
    interpolate,
    rigid_alignment,
)
from mmtrack.io.motive import read_motive_csv
from mmtrack.io.poses import PoseTrack
from mmtrack.rig import Camera
from tests.conftest import shared_data


# --- the paper's metrics on hand-computed cases ---------------------------------
def test_rpe_of_a_known_motion_error() -> None:
    """Truth steps 1 cm along x per sample; the estimate steps 1.3 cm and turns 0.1 rad more each step about z:
    every one-step motion is off by 3 mm and 0.1 rad, whatever the estimate's constant offset."""
    n = 6
    truth_positions = np.outer(np.arange(n), [0.01, 0.0, 0.0])
    truth_quaternions = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    turn = Rotation.from_rotvec(np.outer(0.1 * np.arange(n), [0.0, 0.0, 1.0]))
    # each step: 1.3 cm along the estimate's own x, then a further 0.1 rad turn
    positions = np.zeros((n, 3))
    for k in range(1, n):
        positions[k] = positions[k - 1] + turn[k - 1].apply([0.013, 0.0, 0.0])
    offset = Rotation.from_rotvec([0.3, -0.2, 0.1])
    translation, angle = relative_pose_errors(truth_positions, truth_quaternions, offset.apply(positions) + 5.0,
                                              (offset * turn).as_quat(), delta=1)
    np.testing.assert_allclose(translation, 0.003, atol=1e-12)
    np.testing.assert_allclose(angle, 0.1, atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_eval_agrees_with_evo(tmp_path: Path, capsys, seed: int) -> None:
    """The same TUM files through `mmtrack eval` and evo (test-only): APE and RPE to the printed digits."""
    from evo.core import metrics, sync
    from evo.tools import file_interface

    from mmtrack.cli import main

    rng = np.random.default_rng(seed)
    n = int(rng.integers(60, 200))
    t = 1.7e9 + np.arange(n) / rng.choice([30.0, 60.0, 120.0])
    positions = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0) + [0.0, 0.0, rng.uniform(0.5, 4.0)]
    rotations = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.02, (n, 3)), axis=0))
    noisy_positions = positions + rng.normal(0, rng.uniform(1e-4, 5e-3), (n, 3))
    noisy = Rotation.from_rotvec(rng.normal(0, rng.uniform(1e-3, 2e-2), (n, 3))) * rotations
    kept = np.sort(rng.choice(n, int(0.9 * n), replace=False))  # the estimate lost some frames

    def tum(path: Path, times, p, q) -> Path:
        rows = (" ".join(repr(float(v)) for v in (a, *b, *c)) + "\n" for a, b, c in zip(times, p, q, strict=True))
        path.write_text("".join(rows))
        return path

    truth = tum(tmp_path / "truth.tum", t, positions, rotations.as_quat())
    estimate = tum(tmp_path / "estimate.tum", t[kept], noisy_positions[kept], noisy.as_quat()[kept])
    delta = int(rng.integers(1, 6))
    assert main(["eval", str(estimate), "--truth", str(truth), "--rpe-delta", str(delta)]) == 0
    report = capsys.readouterr().out
    ours_ape = float(report.split("p_rmse")[1].split("cm")[0])
    rpe_text = report.split("  rpe ")[1]
    ours_rpe_cm = float(rpe_text.split("cm")[0])
    ours_rpe_deg = float(rpe_text.split("cm,")[1].split("deg")[0])

    reference, estimated = sync.associate_trajectories(file_interface.read_tum_trajectory_file(str(truth)),
                                                       file_interface.read_tum_trajectory_file(str(estimate)),
                                                       max_diff=0.001)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((reference, estimated))
    statistics = {}
    for relation in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_deg):
        rpe = metrics.RPE(relation, delta=delta, delta_unit=metrics.Unit.frames, all_pairs=False)
        rpe.process_data((reference, estimated))
        statistics[relation] = rpe.get_statistic(metrics.StatisticsType.rmse)
    assert ours_ape == pytest.approx(100 * ape.get_statistic(metrics.StatisticsType.rmse), abs=6e-4)
    assert ours_rpe_cm == pytest.approx(100 * statistics[metrics.PoseRelation.translation_part], abs=6e-4)
    assert ours_rpe_deg == pytest.approx(statistics[metrics.PoseRelation.rotation_angle_deg], abs=6e-4)
def test_p_rmse_of_known_offsets() -> None:
    truth = np.zeros((4, 3))
    estimate = np.array([[0.03, 0.04, 0.0], [0.0, 0.0, 0.05], [-0.03, 0.0, -0.04], [0.0, 0.05, 0.0]])
    assert p_rmse(truth, estimate) == pytest.approx(0.05)  # every error is 5 cm long


def test_q_err_is_half_the_geodesic_angle() -> None:
    angles = np.array([0.1, 0.2, 0.4])
    truth = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    estimate = Rotation.from_rotvec(np.outer(angles, [0.0, 0.0, 1.0])).as_quat()
    assert q_err(truth, estimate) == pytest.approx(np.mean(angles) / 2)  # arccos|q1.q2| = theta / 2
    np.testing.assert_allclose(geodesic_angle(truth, estimate), angles)
    assert q_err(truth, -estimate) == pytest.approx(np.mean(angles) / 2)  # q and -q are one rotation


def test_per_axis_mean_and_std() -> None:
    truth = np.zeros((4, 3))
    estimate = np.array([[0.01, 0.0, 0.1], [0.03, 0.0, 0.1], [0.01, 0.0, 0.1], [0.03, 0.0, 0.1]])
    quats = np.tile([0.0, 0.0, 0.0, 1.0], (4, 1))
    summary = summarize(truth, quats, estimate, quats, detection_rate=0.5)
    np.testing.assert_allclose(summary.axis_mean, [0.02, 0.0, 0.1])
    np.testing.assert_allclose(summary.axis_std, [0.01, 0.0, 0.0], atol=1e-12)
    assert summary.n == 4 and summary.q_err == 0.0 and summary.detection_rate == 0.5


# --- interpolation and clock offsets ---------------------------------------------
def moving(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A smooth trajectory: positions (N, 3) and quaternions (N, 4) at times t."""
    position = np.stack([0.3 * np.sin(1.3 * t), 0.1 * t, 1.0 + 0.2 * np.cos(0.7 * t)], axis=1)
    rotation = Rotation.from_rotvec(np.stack([0.2 * np.sin(t), 0.5 * t, 0.1 * t], axis=1))
    return position, rotation.as_quat()


def moving_truth(rate: float, duration: float = 4.0) -> PoseTrack:
    t = np.arange(0.0, duration, 1.0 / rate)
    return PoseTrack("body", t, *moving(t), np.ones(len(t), dtype=bool))


def test_30hz_samples_against_their_own_120hz_truth() -> None:
    truth = moving_truth(120.0)
    samples = np.arange(0.0, 3.9, 1.0 / 30.0)  # every fourth truth sample
    position, quaternion = moving(samples)
    at_samples = interpolate(truth, samples)
    assert at_samples.valid.all()
    assert p_rmse(position, at_samples.position) < 1e-12 and q_err(quaternion, at_samples.quaternion) < 1e-7
    # half-way between truth samples, linear + SLERP against the smooth curve: still tiny
    midway = samples + 1.0 / 240.0
    position, quaternion = moving(midway)
    between = interpolate(truth, midway)
    assert p_rmse(position, between.position) < 2e-5 and q_err(quaternion, between.quaternion) < 1e-5


def test_interpolation_does_not_bridge_gaps() -> None:
    truth = moving_truth(120.0)
    truth.valid[100:130] = False  # a quarter second occluded
    result = interpolate(truth, np.array([0.5, 0.95, 1.2]))
    assert result.valid.tolist() == [True, False, True]


def test_a_7ms_clock_offset_is_found_to_1ms() -> None:
    truth = moving_truth(120.0)
    camera_times = np.arange(0.2, 3.5, 1.0 / 30.0)
    offset = 0.007  # truth clock = camera clock + 7 ms
    estimate = interpolate(truth, camera_times + offset)
    estimate.t = camera_times
    estimate.position += np.random.default_rng(0).normal(0, 2e-4, estimate.position.shape)
    noisy_truth = moving_truth(120.0)
    noisy_truth.position += np.random.default_rng(1).normal(0, 2e-4, noisy_truth.position.shape)
    found = estimate_clock_offset(estimate, noisy_truth)
    assert abs(found - offset) < 0.001


# --- frame alignment ----------------------------------------------------------------
def random_pose(rng, scale=0.3) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.6, 3)).as_matrix()
    T[:3, 3] = rng.normal(0, scale, 3)
    return T


def test_hand_eye_recovers_the_fixed_transforms() -> None:
    rng = np.random.default_rng(4)
    X, Y = random_pose(rng), random_pose(rng)
    relative = np.array([random_pose(rng) for _ in range(25)])
    tracked = X @ relative @ Y
    X_found, Y_found = hand_eye(relative, tracked)
    np.testing.assert_allclose(X_found, X, atol=1e-6)
    np.testing.assert_allclose(Y_found, Y, atol=1e-6)


def test_rigid_alignment() -> None:
    rng = np.random.default_rng(5)
    T = random_pose(rng)
    source = rng.normal(size=(20, 3))
    target = source @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(rigid_alignment(source, target), T, atol=1e-10)
    track = from_matrices("b", np.arange(3.0), np.array([T, T, T]))
    np.testing.assert_allclose(as_matrices(track)[0], T, atol=1e-12)


# --- ground truth files ---------------------------------------------------------------
def test_motive_csv_export() -> None:
    take = read_motive_csv(shared_data("optitrack-motive-csv", "sample_optitrack_take.csv"))
    assert take.frame_rate == 120.0
    assert len(take.t) == 250 and take.t[-1] == pytest.approx(2.075)
    assert list(take.rigid_bodies) == ["Rigid Body 1"]
    body = take.rigid_bodies["Rigid Body 1"]
    assert body.valid.all()
    np.testing.assert_allclose(np.median(body.position, axis=0), [0.0601, 0.0191, 0.0765], atol=5e-4)
    markers = [take.markers[f"Rigid Body 1:Marker{i}"] for i in (1, 2, 3)]
    sides = sorted(np.median(np.linalg.norm(a - b, axis=1)) for a, b in
                   ((markers[0], markers[1]), (markers[0], markers[2]), (markers[1], markers[2])))
    np.testing.assert_allclose(sides, [0.150, 0.200, 0.250], atol=0.001)  # a 150-200-250 mm right triangle
    # occluded cells are empty: this marker was never seen
    assert np.isnan(take.markers["Unlabeled:105"]).all()
    assert np.isfinite(take.markers["Unlabeled:108"]).all()


def test_motive_refuses_other_files(tmp_path: Path) -> None:
    from mmtrack.errors import InputFileError

    path = tmp_path / "x.csv"
    path.write_text("t,x\n0,1\n")
    with pytest.raises(InputFileError, match="not a Motive CSV export"):
        read_motive_csv(path)


# --- the AprilTag baseline ------------------------------------------------------------
def read_reference(path: Path) -> list[np.ndarray]:
    corners = []
    for line in path.read_text().splitlines():
        numbers = line.replace("(", " ").replace(")", " ").replace(",", " ").split()
        corners.append(np.array([float(v) for v in numbers[1:]]).reshape(4, 2))
    return corners


@pytest.mark.parametrize("stem, expected, at_least",
                         [("33369213973_9d9bb4cc96_c", 12, 12), ("34085369442_304b6bafd9_c", 25, 24),
                          ("34139872896_defdb2f8d9_c", 10, 10)])
def test_apriltag_detection_matches_the_reference_corners(stem: str, expected: int, at_least: int) -> None:
    folder = shared_data("apriltag-nasa")
    image = cv2.imread(str(folder / f"{stem}.jpg"), cv2.IMREAD_GRAYSCALE)
    reference = read_reference(folder / f"{stem}.txt")
    assert len(reference) == expected
    camera = Camera(np.array([[700.0, 0, 399.5], [0, 700.0, 266.0], [0, 0, 1]]), np.zeros(5))
    baseline = AprilTagBaseline(camera, tag_size=0.1, refine_edges=False)
    tags = baseline.detect(image)
    matched = 0
    for ref in reference:
        distance = [np.abs(tag.corners - ref).max() for tag in tags]
        if distance and min(distance) < 0.5:
            matched += 1
            assert min(distance) < 0.25
    assert matched >= at_least


def test_apriltag_pose_on_a_simulated_plate() -> None:
    from mmtrack.geometry import se3_inverse
    from mmtrack.sim.record import render_frames
    from mmtrack.sim.testbed import get_scenario, rgb_camera
    from tests.helpers import rotation_error

    camera, T_left_rgb = rgb_camera()
    baseline = AprilTagBaseline(camera)
    frame = next(render_frames(get_scenario("static-d0.90-a+0.17"), rgb=True, frames=1))
    tags = baseline.detect(frame.rgb)
    assert [tag.tag_id for tag in tags] == [0]
    truth = se3_inverse(T_left_rgb) @ frame.truth["plate"]
    tag = tags[0]
    # a 16-pixel tag: centimetres and degrees, not metres and the 180-degree flips of a wrong corner order
    assert np.linalg.norm(tag.t - truth[:3, 3]) < 0.04
    assert np.rad2deg(np.linalg.norm(rotation_error(tag.R, truth[:3, :3]))) < 10
    assert tag.alternative_px >= tag.reprojection_px  # both planar solutions were weighed


def test_apriltag_corners_are_moved_into_opencvs_pixel_convention() -> None:
    """AprilTag's pixel centres are at +0.5 (apriltag#121), OpenCV's at 0: left as they come, the corners put a
    head-on tag at 0.6 m 0.5 px x 0.6 m / 286 px = 1.05 mm off laterally. Converted, the lateral bias over
    random sub-pixel placements is at the corners' noise (about 0.1 mm here), well under a third of that."""
    from mmtrack.geometry import se3
    from mmtrack.sim.rgb import RgbRenderer, RgbSettings, TagPlate
    from mmtrack.sim.testbed import rgb_camera

    camera, _ = rgb_camera()
    renderer = RgbRenderer(camera, (640, 480), TagPlate(), RgbSettings(), seed=4)
    baseline = AprilTagBaseline(camera)
    rng = np.random.default_rng(4)
    errors = []
    for k in range(12):
        pose = se3(np.eye(3), np.array([*rng.uniform(-0.01, 0.01, 2), 0.6]))
        tags = baseline.detect(renderer.render(lambda t, pose=pose: pose, 0.0, frame=k))
        assert len(tags) == 1
        errors.append(tags[0].t - pose[:3, 3])
    lateral_bias = np.abs(np.mean(errors, axis=0)[:2])
    assert lateral_bias.max() < 0.35e-3, lateral_bias


@pytest.mark.parametrize("seed", range(3))
def test_the_experiments_remaining_time_is_within_20_percent(seed: int) -> None:
    """Kinds whose trials cost ``a + b frames`` (a fixed part and a per-frame part, each its own, with 10 %
    scatter and a slow first trial), run interleaved as the experiment runs them: from the fourth trial on,
    the estimate of what is left is within 20 % of it, until the last 5 % of the run."""
    from mmtrack.eval.experiment import RemainingTime, _interleaved

    rng = np.random.default_rng(seed)
    # (trials, a seconds, b seconds per frame, frame counts): fitted to this machine's trials of the full run
    kinds = {"static": (60, 0.3, 0.057, [60]), "angular": (30, 1.3, 0.058, [419, 210, 105, 53]),
             "linear": (5, 1.0, 0.068, [781, 391, 313, 261])}
    jobs = _interleaved({kind: [(kind, int(rng.choice(frames))) for _ in range(n)]
                         for kind, (n, _, _, frames) in kinds.items()})
    cost = [kinds[kind][1] + kinds[kind][2] * frames for kind, frames in jobs]
    cost = [c * rng.uniform(0.9, 1.1) for c in cost]
    cost[0] *= 2.5  # compiling and caching
    remaining = RemainingTime(jobs)
    total = sum(cost)
    spent = 0.0
    for k, ((kind, frames), seconds) in enumerate(zip(jobs, cost, strict=True), start=1):
        remaining.done(kind, frames, seconds)
        spent += seconds
        actual = total - spent
        if k >= 4 and actual > 0.05 * total:
            assert remaining.seconds_left() == pytest.approx(actual, rel=0.2), (k, kind)


def test_interleaving_keeps_each_kinds_order() -> None:
    from mmtrack.eval.experiment import _interleaved

    assert _interleaved({"a": [1, 2, 3], "b": [10], "c": [20, 21]}) == [1, 10, 20, 2, 21, 3]


def test_experiment_writes_every_row_of_the_papers_tables(tmp_path: Path) -> None:
    """A tiny run (one repetition, 3 frames a trial): tables for every row of Tables I-IV, and figures."""
    from mmtrack.cli import main
    from mmtrack.eval.tables import read_paper_tables

    out = tmp_path / "experiment"
    assert main(["experiment", "--out", str(out), "--repetitions", "1", "--frames", "3"]) == 0
    markdown = (out / "tables.md").read_text()
    for title in ("Table I ", "Table II ", "Table III ", "Table IV "):
        assert title in markdown
    import csv

    with (out / "tables.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    paper = read_paper_tables()
    assert len([r for r in rows if r["table"] in ("I", "II")]) == len([r for r in paper if r["table"] in ("I", "II")])
    assert len([r for r in rows if r["table"] == "III"]) == 3 * 4 and len([r for r in rows if r["table"] == "IV"]) == 12
    # every row of the paper's tables has its figure beside ours
    assert all(r.get("paper_p_rmse_cm") for r in rows if r["table"] in ("I", "II"))
    for figure in ("error_vs_distance.png", "error_vs_velocity.png", "boxplots.png"):
        assert (out / figure).stat().st_size > 10_000
    # a 52 mm tag 2.23 m away is a few pixels wide: the cell says so instead of inventing a number
    assert "not detected" in markdown


def test_eval_camera_body_brings_a_moving_takes_truth_into_the_camera_frame(tmp_path, capsys) -> None:
    """The simulated demo: cameras on the rail and servo, a mocap tracking both the assembly and the plate, its clock
    7 ms ahead. Through the CLI the hand-eye transforms are solved from the estimates (the library's figure, with the
    known transforms, is 0.15 cm); without them a rigid alignment cannot fit a take where the camera moves, and the
    offset search says it ran into its limit instead of reporting a number."""
    from mmtrack.cli import main
    from mmtrack.sim.record import write_recording
    from mmtrack.sim.testbed import get_scenario

    rec = write_recording(get_scenario("demo"), tmp_path / "rec", seed=1, rgb=False)
    out = tmp_path / "poses.csv"
    assert main(["track", "--rig", str(rec / "rig.yaml"), "--bodies", str(rec / "bodies.yaml"), "--left",
                 str(rec / "left"), "--right", str(rec / "right"), "--stamps", str(rec / "stamps.csv"), "--out",
                 str(out)]) == 0
    capsys.readouterr()
    base = ["eval", str(out), "--truth", str(rec / "mocap.csv"), "--truth-body", "plate4"]
    for offset in ("0.007", "auto"):
        assert main([*base, "--camera-body", "assembly", "--offset", offset]) == 0
        report = capsys.readouterr().out
        assert "hand-eye" in report
        assert float(report.split("p_rmse")[1].split("cm")[0]) < 0.25  # sub-millimetre in each axis
    assert main([*base, "--align", "rigid", "--offset", "auto"]) == 0
    assert "clock offset search stopped at its limit" in capsys.readouterr().err
    assert main([*base, "--camera-body", "nobody"]) == 2
    assert "nobody" in capsys.readouterr().err
