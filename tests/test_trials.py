"""The trial runner: a reduced protocol dry-run against the simulated testbed, scored against its own NatNet
truth, agrees with the simulator's direct run of the same trials; the live path records through the camera
doubles; a protocol file is checked before anything moves."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from mmtrack.config import CameraConfig
from mmtrack.errors import InputFileError
from mmtrack.eval.experiment import run_trial
from mmtrack.io.poses import read_pose_csv
from mmtrack.sim.testbed import Scenario, get_scenario, linear_motion, plate_body
from mmtrack.testbed.run import run_protocol
from mmtrack.testbed.trials import load_protocol, score_trial

REDUCED = """\
static: {distances: [0.9], angles: [0.17], repetitions: 1, frames: 30}
angular: {speeds: [0.4], repetitions: 1}
linear: {speeds_cm: [30], near: 0.9, far: 1.2, repetitions: 1}
rail: {positioning_speed: 1.0}
servo: {positioning_speed: 3.0}
"""


def test_a_dry_run_scores_as_the_direct_simulation_of_its_trials(tmp_path: Path) -> None:
    protocol = tmp_path / "protocol.yaml"
    protocol.write_text(REDUCED)
    folders = run_protocol(protocol, tmp_path / "trials", dry_run=True, seed=3)
    assert [f.name for f in folders] == ["static-d0.90-a+0.17-r01", "angular-w0.40-r01", "linear-v30-r01"]
    direct = {"static": (get_scenario("static-d0.90-a+0.17"), 30), "angular": (get_scenario("angular-w0.40"), None),
              "linear": (Scenario("linear", "0.9 -> 1.2 -> 0.9 m", linear_motion(0.3, 0.9, 1.2), 61, [plate_body()],
                                  kind="linear"), None)}
    for folder in folders:
        for name in ("left", "right", "rgb"):
            assert len(list((folder / name).iterdir())) >= 29
        for name in ("stamps.csv", "rgb_stamps.csv", "commanded.csv", "reported.csv", "natnet.csv", "trial.yaml"):
            assert (folder / name).stat().st_size > 0
        score = score_trial(folder)
        # a frame without truth is one where the simulated Motive, paced by this busy process, left a gap
        # of more than 2.5 mocap periods: on an idle machine none or one, on a loaded one a few
        assert score.frames >= 28 and score.matched >= 0.8 * score.frames
        scenario, frames = direct[score.kind]
        result = run_trial(scenario, seed=3, frames=frames)[0]["mmtrack"]
        # two estimates of a p_rmse from n frames of independent noise each scatter by p / sqrt(2 n):
        # three sigmas of their difference
        n = min(score.matched, len(result.t))
        bound = 3 * np.sqrt(2) * (100 * result.p_rmse) / np.sqrt(2 * n)
        assert abs(score.p_rmse_cm - 100 * result.p_rmse) < bound, (folder.name, score, 100 * result.p_rmse)
        # the devices' own record: the servo swept, the rail went out and back
        reported = np.genfromtxt(folder / "reported.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
        servo = reported["value"][reported["device"] == "servo"]
        rail = reported["value"][reported["device"] == "rail"]
        if score.kind == "angular":
            assert servo.min() < np.radians(-15) and servo.max() > np.radians(15)
        if score.kind == "linear":
            # out and back home: the lowest position is home whenever the first report lands (on a loaded
            # host the first poll can come after the carriage has left: 14 mm out, once)
            assert rail.max() - rail.min() > 0.25 and abs(rail[-1] - rail.min()) < 0.01


def test_the_live_path_records_a_trial_window_through_the_cameras(tmp_path: Path) -> None:
    """``mmtrack testbed run`` without --dry-run: the drivers on the simulated devices' ports, the NatNet
    client on the simulated Motive, and real capture threads on camera doubles that play a recording."""
    import yaml

    from mmtrack.sim.record import write_recording
    from mmtrack.testbed.simulated_testbed import SimulatedTestbed

    # 5 s of play (the scenario's own is 2 s): the doubles start with the session, before homing and
    # positioning, and play once
    scenario = dataclasses.replace(get_scenario("static-d0.90-a+0.00"), frames=150)
    recording = write_recording(scenario, tmp_path / "rec", seed=1, rgb=True)
    settings = {"static": {"distances": [0.9], "angles": [0.0], "repetitions": 1, "frames": 15},
                "rail": {"positioning_speed": 1.0}, "servo": {"positioning_speed": 3.0},
                "cameras": {"left": f"play:{recording}/left", "right": f"play:{recording}/right",
                            "rgb": f"play:{recording}/rgb", "rig": str(recording / "rig.yaml"),
                            "bodies": str(recording / "bodies.yaml")}}
    draft = tmp_path / "draft.yaml"
    draft.write_text(yaml.safe_dump(settings))
    protocol = load_protocol(draft)
    testbed = SimulatedTestbed(protocol, seed=1)  # writes its ports into the protocol
    try:
        live = tmp_path / "protocol.yaml"
        live.write_text(yaml.safe_dump(protocol.settings))
        (folder,) = run_protocol(live, tmp_path / "trials", trials=protocol.trials()[:1])
    finally:
        testbed.close()
    record = yaml.safe_load((folder / "trial.yaml").read_text())
    stamps = np.loadtxt(folder / "stamps.csv", delimiter=",", skiprows=1, ndmin=2)[:, 1]
    assert len(stamps) >= 3 and record["start"] <= stamps.min() and stamps.max() <= record["end_time"]
    lefts, rights = sorted((folder / "left").iterdir()), sorted((folder / "right").iterdir())
    assert len(lefts) == len(stamps) == len(rights)
    played = {side: [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in sorted((recording / side).iterdir())]
              for side in ("left", "right")}
    kept = []
    for left, right in zip(lefts, rights, strict=True):  # each kept pair is one frame of the recording, whole
        k = next(i for i, image in enumerate(played["left"]) if np.array_equal(image, cv2.imread(str(left), -1)))
        assert np.array_equal(played["right"][k], cv2.imread(str(right), -1))
        kept.append(k)
    # the double plays frame k at its start + the recording's time of k: every frame due inside the window
    # is kept or counted lost (a queue drop counted while the window was open may be of a frame just before
    # it, and one due just before it closed may be dropped after: one queue's worth either way)
    recorded = np.loadtxt(recording / "stamps.csv", delimiter=",", skiprows=1, ndmin=2)[:, 1]
    due = stamps[0] - (recorded[kept[0]] - recorded[0]) + (recorded - recorded[0])
    assert np.allclose(due[kept], stamps)
    assert due[-1] > record["end_time"], "the recording ran out before the window closed: play a longer one"
    in_window = int(np.count_nonzero((due >= record["start"]) & (due <= record["end_time"])))
    queue = CameraConfig().queue  # the protocol sets no camera config: the default's
    assert abs(len(stamps) + record["frames_lost"]["stereo"] - in_window) <= queue, (len(stamps), record)
    rgb = np.loadtxt(folder / "rgb_stamps.csv", delimiter=",", skiprows=1, ndmin=2)
    # the RGB double plays the recording's frames too, from when it was opened (a little after the pair)
    assert len(rgb) >= 3 and len(rgb) + record["frames_lost"]["rgb"] <= in_window + queue
    assert len(list((folder / "rgb").iterdir())) == len(rgb)
    assert np.all((record["start"] <= rgb[:, 1]) & (rgb[:, 1] <= record["end_time"]))
    natnet = read_pose_csv(folder / "natnet.csv")
    assert set(natnet) == {"assembly", "plate"} and len(natnet["plate"]) > 0.5 * 120 * (stamps[-1] - stamps[0])
    assert (folder / "bodies.yaml").read_text() == (recording / "bodies.yaml").read_text()


@pytest.mark.parametrize("text, expected", [
    ("static: {distance: [1.0]}\n", "unknown key 'static.distance'"),
    ("static: {distances: [0.1]}\n", "outside rail.travel"),
    ("angular: {speeds: [0.0]}\n", "angular.speeds must be a positive number"),
    ("linear: {repetitions: 0}\n", "linear.repetitions must be a whole number >= 1"),
    ("fps: .nan\n", "fps must be a positive number"),
])
def test_a_bad_protocol_is_refused_before_anything_moves(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "protocol.yaml"
    path.write_text(text)
    with pytest.raises(InputFileError, match=expected):
        load_protocol(path)


def test_the_shipped_protocol_is_the_papers() -> None:
    protocol = load_protocol(Path(__file__).resolve().parents[1] / "hardware" / "testbed" / "protocol.yaml")
    trials = protocol.trials()
    kinds = [t.kind for t in trials]
    assert (kinds.count("static"), kinds.count("angular"), kinds.count("linear")) == (4 * 3 * 30, 4 * 30, 4 * 5)
