"""Bodies without a ruler: define from a recording, refine from motion, check a file; on random bodies and ranges,
against the simulator's exact markers, and on the real PS3 Eye recording."""

from __future__ import annotations

import csv
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from mmtrack.bodies import BodyModel, load_bodies, save_bodies
from mmtrack.body_calibration import MOVED_FLOOR_M, check_body, define_body, observe_body, refine_body, sight_markers
from mmtrack.cli import main
from mmtrack.config import SmootherConfig, TrackerConfig
from mmtrack.errors import InputFileError
from mmtrack.io.sources import StereoFrame
from mmtrack.pipeline import FramePipeline
from mmtrack.pose import kabsch
from mmtrack.sim.record import render_frames, write_recording
from mmtrack.sim.testbed import MARKER_DIAMETER, Scenario, angular_motion, paper_rig, static_motion
from mmtrack.smoother import marker_sigmas
from tests.conftest import shared_data

RIG = paper_rig()


def random_body(rng: np.random.Generator, name: str = "random") -> BodyModel:
    """3-5 flat discs (30 mm) on a plate of 15-25 cm, at least 6 cm apart (closer, their blobs merge at range),
    no two distances within 3 mm (else the body has a near symmetry, and no file could tell its markers apart)."""
    count = int(rng.integers(3, 6))
    size = rng.uniform(0.15, 0.25)
    for _ in range(100000):
        markers = np.column_stack([rng.uniform(-size / 2, size / 2, (count, 2)), np.zeros(count)])
        separation = np.linalg.norm(markers[:, None] - markers[None], axis=2) + np.eye(count)
        distances = np.sort(separation[np.triu_indices(count, 1)])
        if separation.min() > 0.06 and np.diff(distances).min() > 0.003:
            return BodyModel(name, 1, markers - markers.mean(axis=0), MARKER_DIAMETER)
    raise AssertionError("no body drawn")  # pragma: no cover


def _frames(scenario: Scenario, seed: int) -> list[StereoFrame]:
    return [StereoFrame(f.index, f.t, f.left, f.right) for f in render_frames(scenario, RIG, seed=seed)]


def _aligned_error(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-marker error once the estimate is rigidly fitted to the truth (a body frame is a choice)."""
    R, t = kabsch(estimate, truth)
    return np.linalg.norm(estimate @ R.T + t - truth, axis=1)


@pytest.mark.parametrize("seed", [11, 12])
def test_refine_recovers_markers_perturbed_by_3_mm(seed: int) -> None:
    """300 frames of a 60-degree sweep at 1 m: back to <= 0.3 mm of the exact markers (the issue's bound), with a
    sigma that covers the error."""
    rng = np.random.default_rng(seed)
    truth = random_body(rng)
    scenario = Scenario("sweep", "60 degrees at 0.4 rad/s, 1 m", angular_motion(0.4, 1.0, np.deg2rad(60.0)), 300,
                        [truth], kind="angular")
    frames = _frames(scenario, seed)
    offsets = rng.normal(size=truth.markers.shape)
    perturbed = replace(truth, markers=truth.markers + 0.003 * offsets / np.linalg.norm(offsets, axis=1)[:, None])
    config = TrackerConfig()
    result = refine_body(observe_body(frames, RIG, perturbed, config), RIG, perturbed, config)
    error = _aligned_error(result.body.markers, truth.markers)
    print(f"{len(truth)} markers: error {np.round(1e3 * error, 3)} mm, sigma "
          f"{np.round(1e3 * np.linalg.norm(result.correction_sigma, axis=1), 3)} mm, RMS {result.rms_before:.3f} -> "
          f"{result.rms_after:.4f} px")
    assert result.frames >= 270  # found by distances alone, within 10 mm, in most frames
    assert np.all(error <= 0.0003)
    assert np.all(error <= 3.0 * np.linalg.norm(result.correction_sigma, axis=1))
    assert result.rms_after < 0.2 * result.rms_before
    # the correction is what was wrong in the file, in the file's own frame
    assert np.all(_aligned_error(perturbed.markers + result.correction, truth.markers) <= 0.0003)


@pytest.mark.parametrize("seed", [22, 61])
def test_refine_follows_one_minimum_of_a_far_flat_body_through_the_take(seed: int) -> None:
    """Generated scenes with a flat body of 4 discs imaged under 4 px wide (the first two such smooth-motion
    scenes of the generator): each frame's fit lands in either minimum of the pose, and a refinement through a
    mix of them pulls the shape off by several times its sigma (0.4-0.55 mm against 0.12 on seed 22)."""
    import itertools

    import cv2

    from mmtrack.body_calibration import pose_paths
    from mmtrack.sim.generalization import generate_scene

    scene = generate_scene(seed, frames=300)
    rendered = list(render_frames(scene, scene.rig, seed=seed + 1_000_003))
    truth = scene.bodies[0]
    rng = np.random.default_rng(seed + 7)
    offsets = rng.normal(size=truth.markers.shape)
    file = replace(truth, markers=truth.markers + 0.003 * offsets / np.linalg.norm(offsets, axis=1)[:, None])
    config = TrackerConfig()
    observations = observe_body([StereoFrame(f.index, f.t, f.left, f.right) for f in rendered], scene.rig, file,
                                config)
    poses = {round(f.t, 9): f.truth[truth.name][:3, :3] for f in rendered}

    def angle(R: np.ndarray, t: float) -> float:
        return float(np.linalg.norm(cv2.Rodrigues(R @ poses[round(t, 9)].T)[0]))

    paths = pose_paths(scene.rig, observations)
    # a frame is in the wrong minimum when the other one lies nearer the truth (at this range the rotation's own
    # noise is tenths of a radian, so a fixed angle would not tell a flip from noise)
    nearest = [min(angle(f.R, t) for f in options) for options, (t, _) in zip(paths.candidates, observations,
                                                                                strict=True)]

    def wrong(fits: list) -> float:
        return float(np.mean([angle(f.R, t) > a for f, (t, _), a in zip(fits, observations, nearest, strict=True)]))

    mixed = wrong([o.fit for _, o in observations])
    right = min(wrong(paths.path(list(starts))) for starts in itertools.product((0, 1), repeat=len(paths.segments)))
    result = refine_body(observations, scene.rig, file, config)
    error = _aligned_error(result.body.markers, truth.markers)
    sigma = np.linalg.norm(result.body.marker_sigma, axis=1)
    print(f"per-frame fits in the other minimum: {mixed:.2f}; best path {right:.2f}; error "
          f"{np.round(1e3 * error, 3)} mm, sigma {np.round(1e3 * sigma, 3)} mm")
    assert mixed > 0.02  # the take does mix the minima
    assert right <= 0.02
    assert np.all(error <= 3.0 * sigma) and np.all(error <= 0.0003)


def test_refine_takes_each_held_pose_of_a_take_on_its_own() -> None:
    """A generated take that holds three poses, jumping between them (seed 18: two flat bodies of spheres at
    1-3 m): a path carried across a jump by continuity lands in an arbitrary minimum of the next pose, and the
    shape went 1-3.6 mm off; each stretch between jumps now picks its own minimum."""
    from mmtrack.body_calibration import pose_paths
    from mmtrack.sim.generalization import generate_scene

    scene = generate_scene(18, frames=300)
    assert scene.kind == "hold"
    frames = [StereoFrame(f.index, f.t, f.left, f.right)
              for f in render_frames(scene, scene.rig, seed=18 + 1_000_003)]
    rng = np.random.default_rng(18 + 7)
    config = TrackerConfig()
    for truth in scene.bodies:
        offsets = rng.normal(size=truth.markers.shape)
        file = replace(truth, markers=truth.markers + 0.003 * offsets / np.linalg.norm(offsets, axis=1)[:, None])
        observations = observe_body(frames, scene.rig, file, config)
        assert len(pose_paths(scene.rig, observations).segments) == 3  # the holds
        result = refine_body(observations, scene.rig, file, config)
        error = _aligned_error(result.body.markers, truth.markers)
        assert np.all(error <= 3.0 * np.linalg.norm(result.body.marker_sigma, axis=1)) and np.all(error <= 0.0003)


@pytest.mark.parametrize("seed", [21, 22, 23])
def test_define_from_a_still_take_is_within_twice_the_triangulation_bound(seed: int) -> None:
    """The mean of N triangulations: error within 2x sqrt(trace(C)/N), C each point's first-order covariance from
    its detections' sigmas (which the detection benchmark shows at 0.8-1.25x the image's Cramer-Rao bound)."""
    rng = np.random.default_rng(seed)
    truth = random_body(rng)
    distance, yaw, count = rng.uniform(0.7, 1.4), rng.uniform(-0.3, 0.3), 40
    frames = _frames(Scenario("still", "held still", static_motion(distance, yaw), count, [truth]), seed)
    config = TrackerConfig()
    defined = define_body(sight_markers(frames, RIG, config), "new", 2, float(RIG.left.K[0, 0]))
    assert defined.frames == count and len(defined.body) == len(truth)
    pipeline = FramePipeline(RIG, [], config)
    traces = [np.trace(c) for f in frames for c in pipeline.markers(f.left, f.right)[3].covariance]
    bound = np.sqrt(np.mean(traces) / count)
    # the defined markers are in an order of their own: pair them with the truth by their distances to the others
    order = _paired_by_distances(defined.body.markers, truth.markers)
    error = _aligned_error(defined.body.markers, truth.markers[order])
    print(f"{len(truth)} markers at {distance:.2f} m: RMS error {1e3 * np.sqrt(np.mean(error**2)):.4f} mm, "
          f"bound {1e3 * bound:.4f} mm")
    assert np.sqrt(np.mean(error**2)) <= 2.0 * bound
    # the body frame: centroid origin, markers in its xy-plane, facing the cameras along -z
    assert np.abs(defined.body.markers.mean(axis=0)).max() < 1e-9
    assert np.abs(defined.body.markers[:, 2]).max() < 1e-4
    assert defined.body.marker_sigma.shape == truth.markers.shape
    assert abs(defined.body.marker_diameter - MARKER_DIAMETER) < 0.1 * MARKER_DIAMETER


def _paired_by_distances(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """For each estimated marker, the true marker with the same sorted distances to the others."""
    def signature(points: np.ndarray) -> np.ndarray:
        return np.sort(np.linalg.norm(points[:, None] - points[None], axis=2), axis=1)

    cost = np.abs(signature(truth)[:, None, :] - signature(estimate)[None, :, :]).sum(axis=2)
    rows, cols = linear_sum_assignment(cost)
    return rows[np.argsort(cols)]


@pytest.fixture(scope="module")
def moving(tmp_path_factory) -> Path:
    """A recording of the plate moving, with a fourth marker the file will get wrong, or that is covered."""
    rng = np.random.default_rng(5)
    body = random_body(rng, "plate")
    while len(body) < 4:
        body = random_body(rng, "plate")
    scenario = Scenario("sweep", "sweep at 1 m", angular_motion(0.4, 1.0, np.deg2rad(50.0)), 120, [body],
                        kind="angular")
    return write_recording(scenario, tmp_path_factory.mktemp("bodies") / "rec", seed=5, rgb=False)


def _inputs(recording: Path) -> list[str]:
    return ["--rig", str(recording / "rig.yaml"), "--left", str(recording / "left"), "--right",
            str(recording / "right"), "--stamps", str(recording / "stamps.csv")]


def test_check_flags_the_marker_that_moved_and_passes_the_others(moving: Path, tmp_path: Path, capsys) -> None:
    (body,) = load_bodies(moving / "bodies.yaml")
    frames = list(_recording_frames(moving))
    config = TrackerConfig()
    exact = check_body(observe_body(frames, RIG, body, config), RIG, body, config)
    assert [c.verdict for c in exact] == ["ok"] * len(body)
    moved = replace(body, markers=body.markers + np.array([[0.0, 0.0, 0.0]] * (len(body) - 1) + [[0.004, 0, 0]]))
    checks = check_body(observe_body(frames, RIG, moved, config), RIG, moved, config)
    assert [c.verdict for c in checks] == ["ok"] * (len(body) - 1) + ["moved"]
    assert np.linalg.norm(checks[-1].correction + [0.004, 0, 0]) < 0.0003  # the recording puts it back
    assert all(np.linalg.norm(c.correction) < MOVED_FLOOR_M for c in checks[:-1])
    save_bodies([moved], tmp_path / "moved.yaml")
    assert main(["bodies", "check", *_inputs(moving), "--bodies", str(tmp_path / "moved.yaml")]) == 0
    captured = capsys.readouterr()
    assert f"marker {len(body) - 1}: MOVED" in captured.out and "disagree with the recording" in captured.err


def _recording_frames(recording: Path):
    from mmtrack.io.sources import StereoSource

    return StereoSource(recording / "left", recording / "right", stamps=recording / "stamps.csv")


def test_check_flags_a_marker_that_fell_off(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    body = random_body(rng, "plate")
    while len(body) < 4:
        body = random_body(rng, "plate")
    gone = len(body) - 1
    scenario = Scenario("sweep", "a marker fell off", angular_motion(0.4, 1.0, np.deg2rad(40.0)), 60, [body],
                        hidden={"plate": lambda frame: {gone}}, kind="angular")
    frames = _frames(scenario, 8)
    config = TrackerConfig()
    checks = check_body(observe_body(frames, RIG, body, config), RIG, body, config)
    assert [c.verdict for c in checks] == ["ok"] * gone + ["missing"]
    assert checks[-1].seen_fraction == 0.0


def test_refine_cli_writes_the_refined_body_and_keeps_the_others(moving: Path, tmp_path: Path, capsys) -> None:
    (body,) = load_bodies(moving / "bodies.yaml")
    wrong = replace(body, markers=body.markers + 0.002 * np.sign(body.markers))
    other = BodyModel("wand", 9, np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.05, 0.17, 0.0]]), 0.02)
    save_bodies([wrong, other], tmp_path / "bodies.yaml")
    out = tmp_path / "refined.yaml"
    assert main(["bodies", "refine", *_inputs(moving), "--bodies", str(tmp_path / "bodies.yaml"), "--name", "plate",
                 "--out", str(out)]) == 0
    report = capsys.readouterr().out
    assert "reprojection RMS" in report and "marker 0: moved" in report
    refined, kept = load_bodies(out)
    assert kept.name == "wand" and np.array_equal(kept.markers, other.markers)
    assert np.all(_aligned_error(refined.markers, body.markers) < 0.0003)
    assert refined.marker_sigma is not None and np.all(refined.marker_sigma > 0)


def test_define_cli_refuses_a_body_the_file_cannot_tell_apart(moving: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "bodies.yaml"
    shutil.copy(moving / "bodies.yaml", out)
    assert main(["bodies", "define", *_inputs(moving), "--name", "again", "--id", "7", "--out", str(out),
                 "--append"]) == 2
    assert "cannot be told apart" in capsys.readouterr().err
    assert main(["bodies", "define", *_inputs(moving), "--name", "again", "--id", "7", "--out", str(out)]) == 2
    assert "give --append" in capsys.readouterr().err
    assert main(["bodies", "define", *_inputs(moving), "--name", "x", "--id", "7", "--out", str(tmp_path / "n.yaml"),
                 "--frame", "0,0,1"]) == 2
    assert "three different marker numbers" in capsys.readouterr().err
    assert main(["bodies", "define", *_inputs(moving), "--name", "x", "--id", "7", "--out", str(tmp_path / "n.yaml"),
                 "--frame", "0,1,2"]) == 0
    (new,) = load_bodies(tmp_path / "n.yaml")
    np.testing.assert_allclose(new.markers[0], 0.0, atol=1e-12)  # origin at A
    assert abs(new.markers[1, 1]) < 1e-12 and abs(new.markers[1, 2]) < 1e-12 and new.markers[1, 0] > 0  # x to B
    assert abs(new.markers[2, 2]) < 1e-12 and new.markers[2, 1] > 0  # C in the xy-plane, at positive y


def test_marker_sigmas_round_trip_and_reach_the_smoother(tmp_path: Path) -> None:
    body = BodyModel("b", 1, np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.12, 0.0]]), 0.02,
                     marker_sigma=np.array([[1e-4, 2e-4, 3e-4]] * 3))
    save_bodies([body], tmp_path / "b.yaml")
    (loaded,) = load_bodies(tmp_path / "b.yaml")
    np.testing.assert_array_equal(loaded.marker_sigma, body.marker_sigma)
    np.testing.assert_allclose(marker_sigmas(loaded, SmootherConfig())[1], [1e-4, 2e-4, 3e-4])
    np.testing.assert_allclose(marker_sigmas(replace(loaded, marker_sigma=None), SmootherConfig())[1],
                               [SmootherConfig().landmark_sigma] * 3)
    (tmp_path / "bad.yaml").write_text((tmp_path / "b.yaml").read_text().replace("0.0003", "-0.0003"))
    with pytest.raises(InputFileError, match="marker_sigma must list a positive"):
        load_bodies(tmp_path / "bad.yaml")


def test_define_on_the_real_ps3_eye_recording(tmp_path: Path, capsys) -> None:
    """Three real markers, no truth: the defined body's distances are the per-frame median distances within 1 %,
    and tracking with it finds the body in >= 99 % of the frames where all three markers are matched."""
    data = shared_data("ir-stereo-ps3eye")
    rig = tmp_path / "ps3eye"
    rig.mkdir()
    shutil.copy(data / "left.yml", rig / "left.yaml")
    shutil.copy(data / "right.yml", rig / "right.yaml")
    inputs = ["--rig", str(rig), "--left", str(data / "output_left_new.avi"), "--right",
              str(data / "output_right_new.avi")]
    assert main(["bodies", "define", *inputs, "--name", "wand3", "--id", "1", "--out", str(tmp_path / "b.yaml")]) == 0
    (body,) = load_bodies(tmp_path / "b.yaml")
    assert main(["markers", *inputs, "--out", str(tmp_path / "markers.csv")]) == 0
    with (tmp_path / "markers.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    frames = np.array([int(r["frame"]) for r in rows])
    points = np.array([[float(r[k]) for k in "xyz"] for r in rows])
    three = [f for f in np.unique(frames) if np.sum(frames == f) == 3]
    sides = np.array([np.sort(np.linalg.norm(points[frames == f][[0, 0, 1]] - points[frames == f][[1, 2, 2]],
                                             axis=1)) for f in three])
    body_sides = np.sort(body.distances[np.triu_indices(3, 1)])
    print(f"defined {np.round(body_sides, 4)} m, per-frame median {np.round(np.median(sides, axis=0), 4)} m")
    np.testing.assert_allclose(body_sides, np.median(sides, axis=0), rtol=0.01)
    # a real rig's calibration is worth ~0.3 px, not the detections' hundredths: the README's setting for real rigs
    config = tmp_path / "real.yaml"
    config.write_text("smoother:\n  pixel_sigma_floor: 0.5\n")
    capsys.readouterr()
    assert main(["track", *inputs, "--bodies", str(tmp_path / "b.yaml"), "--config", str(config), "--out",
                 str(tmp_path / "poses.csv")]) == 0
    with (tmp_path / "poses.csv").open() as handle:
        valid = {round(float(r["t"]) * 50) for r in csv.DictReader(handle) if r["valid"] == "1"}
    tracked = np.mean([f in valid for f in three])
    print(f"tracked in {100 * tracked:.2f} % of the {len(three)} frames with three matched markers")
    assert tracked >= 0.99


def test_tracking_with_refined_files_matches_the_exact_markers_on_generated_scenes() -> None:
    """The suite's first generated scenes (random rigs, bodies, ranges): files 3 mm off, refined on another take,
    track within 10 % of the exact files (the issue's bound; `mmtrack bench --refinement` runs more scenes)."""
    from mmtrack.eval.suite import run_refinement_suite

    _, markers, totals, _ = run_refinement_suite(3, frames=20, take_frames=150)
    ratio = float(totals.split("refined / exact ")[1].split(")")[0])
    print(markers, totals, sep="\n")
    assert ratio <= 1.10
    assert float(markers.split("max ")[1].split(" mm")[0]) < 0.3
