"""Poses out, live: subscribers in other processes on loopback receive every valid pose, in order, as written.

The ROS 2 peer is a cyclonedds reader with the IDL types (what a ROS 2 node's
rmw does underneath); the Foxglove peer speaks the WebSocket protocol itself.
Both are checked against the CSV the same run wrote.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from mmtrack.cli import main
from mmtrack.io.poses import read_pose_csv
from mmtrack.sim.record import write_recording
from mmtrack.sim.testbed import get_scenario

ROOT = Path(__file__).resolve().parents[1]
FRAMES = 110  # the occlusion scenario hides the whole body in frames 90-99


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    # occlusion: the body is hidden for part of the take, so some frames have no valid pose to send
    return write_recording(get_scenario("occlusion"), tmp_path_factory.mktemp("pub") / "rec", seed=4, frames=FRAMES,
                           rgb=False)


def _peer(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _track(recording: Path, out: Path, config: Path, *extra: str) -> list[str]:
    return ["track", "--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml"),
            "--left", str(recording / "left"), "--right", str(recording / "right"), "--stamps",
            str(recording / "stamps.csv"), "--out", str(out), "--config", str(config), *extra]


def _valid(out: Path):
    poses = read_pose_csv(out)["plate4"]
    return poses.select(poses.valid)


def test_ros2_subscriber_in_another_process_receives_every_valid_pose(recording: Path, tmp_path: Path) -> None:
    config = tmp_path / "tracker.yaml"
    config.write_text("publish:\n  wait_for_subscribers: 20.0\n")
    listener = _peer("tests.peers.ros2_listener", "rt/mmtrack/plate4/pose", "60")
    try:
        assert listener.stdout.readline().strip() == "ready"
        out = tmp_path / "poses.csv"
        assert main(_track(recording, out, config, "--publish", "ros2")) == 0
        expected = _valid(out)
        lines, _ = listener.communicate(timeout=60)
    finally:
        listener.kill()
    messages = [json.loads(line) for line in lines.splitlines()]
    poses = [m for m in messages if m["topic"] == "pose"]
    tfs = [m for m in messages if m["topic"] == "tf"]
    assert 0 < len(expected) < FRAMES  # the occlusion leaves frames without a valid pose: none is sent for them
    assert len(poses) == len(expected) and len(tfs) == len(expected)
    stamps = np.array([m["sec"] + 1e-9 * m["nanosec"] for m in poses])
    np.testing.assert_allclose(stamps, expected.t, rtol=0, atol=1e-9)  # capture stamps, in order
    np.testing.assert_array_equal([m["position"] for m in poses], expected.position)
    np.testing.assert_array_equal([m["quaternion"] for m in poses], expected.quaternion)
    np.testing.assert_array_equal([np.reshape(m["covariance"], (6, 6)) for m in poses], expected.covariance)
    assert {m["frame_id"] for m in poses} == {"left_camera_optical_frame"}
    for tf, position in zip(tfs, expected.position, strict=True):
        (transform,) = tf["transforms"]
        assert (transform["frame_id"], transform["child"]) == ("left_camera_optical_frame", "plate4")
        np.testing.assert_array_equal(transform["translation"], position)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_foxglove_client_in_another_process_receives_every_valid_pose(recording: Path, tmp_path: Path) -> None:
    port = _free_port()
    config = tmp_path / "tracker.yaml"
    config.write_text(f"publish:\n  wait_for_subscribers: 20.0\n  foxglove_port: {port}\n")
    client = _peer("tests.peers.foxglove_client", str(port), "40")
    try:
        out = tmp_path / "poses.csv"
        assert main(_track(recording, out, config, "--publish", "foxglove")) == 0
        lines, _ = client.communicate(timeout=60)
    finally:
        client.kill()
    expected = _valid(out)
    records = [json.loads(line) for line in lines.splitlines()]
    advertised = {r["advertised"]: r for r in records if "advertised" in r}
    assert set(advertised) == {"/mmtrack/plate4/pose", "/tf"}
    assert advertised["/tf"]["schemaName"] == "tf2_msgs/msg/TFMessage"
    assert {(r["encoding"], r["schemaEncoding"]) for r in advertised.values()} == {("cdr", "ros2msg")}
    store = get_typestore(Stores.ROS2_HUMBLE)
    poses = [store.deserialize_cdr(bytes.fromhex(r["payload"]), "geometry_msgs/msg/PoseWithCovarianceStamped")
             for r in records if r.get("topic") == "/mmtrack/plate4/pose"]
    tfs = [store.deserialize_cdr(bytes.fromhex(r["payload"]), "tf2_msgs/msg/TFMessage")
           for r in records if r.get("topic") == "/tf"]
    log_times = [r["log_time"] for r in records if r.get("topic") == "/mmtrack/plate4/pose"]
    assert len(poses) == len(tfs) == len(expected) > 0
    np.testing.assert_allclose(np.array(log_times) * 1e-9, expected.t, atol=1e-9)
    np.testing.assert_array_equal([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z]
                                   for m in poses], expected.position)
    np.testing.assert_array_equal([np.reshape(m.pose.covariance, (6, 6)) for m in poses], expected.covariance)
    assert [tf.transforms[0].child_frame_id for tf in tfs] == ["plate4"] * len(expected)


def test_publish_errors(recording: Path, tmp_path: Path, capsys, monkeypatch) -> None:
    config = tmp_path / "tracker.yaml"
    config.write_text("publish:\n  wait_for_subscribers: 0.0\n")
    base = ["track", "--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml"),
            "--left", str(recording / "left"), "--right", str(recording / "right"), "--stamps",
            str(recording / "stamps.csv"), "--config", str(config)]
    assert main(base) == 2
    assert "give --out FILE (or --out - for standard output), --publish, --view, or several" in capsys.readouterr().err
    monkeypatch.setenv("ROS_DOMAIN_ID", "robot")
    assert main([*base, "--publish", "ros2"]) == 2
    assert "ROS_DOMAIN_ID must be an integer" in capsys.readouterr().err
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        config.write_text(f"publish:\n  wait_for_subscribers: 0.0\n  foxglove_port: {taken.getsockname()[1]}\n")
        assert main([*base, "--publish", "foxglove"]) == 2
        assert "--publish foxglove: cannot serve on 127.0.0.1" in capsys.readouterr().err
