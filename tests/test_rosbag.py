"""ROS 2 bags: stereo images in, PoseWithCovarianceStamped out (written and read back with rosbags)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from mmtrack.cli import main
from mmtrack.io.poses import read_pose_csv
from mmtrack.io.rosbag import write_image_bag
from mmtrack.sim.record import render_frames, write_recording
from mmtrack.sim.testbed import get_scenario


@pytest.fixture(scope="module")
def bag_and_recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ros")
    scenario = get_scenario("occlusion")
    recording = write_recording(scenario, folder / "rec", seed=2, frames=20, rgb=False)
    # a camera driver's stamps: nanoseconds since the epoch, not zero-based
    frames = [(1.7e9 + f.t, f.left, f.right) for f in render_frames(scenario, seed=2, frames=20)]
    write_image_bag(folder / "stereo_bag", frames)
    return folder / "stereo_bag", recording


def test_track_reads_a_bag_and_writes_one(bag_and_recording, tmp_path: Path) -> None:
    bag, recording = bag_and_recording
    out = tmp_path / "poses.bag"
    args = ["track", "--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml"),
            "--left", f"{bag}:/left/image_raw", "--right", f"{bag}:/right/image_raw", "--out", str(out)]
    assert main(args) == 0
    store = get_typestore(Stores.ROS2_HUMBLE)
    truth = read_pose_csv(recording / "truth.csv")["plate4"]
    with Reader(out) as reader:
        assert [c.topic for c in reader.connections] == ["/mmtrack/plate4/pose"]
        messages = [store.deserialize_cdr(raw, c.msgtype) for c, _, raw in reader.messages()]
    assert len(messages) == 20
    first = messages[0]
    assert first.header.frame_id == "left_camera"
    assert first.header.stamp.sec == 1_700_000_000  # the images' own stamps
    position = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for m in messages])
    assert np.abs(position - truth.position).max() < 0.005
    covariance = np.asarray(first.pose.covariance).reshape(6, 6)
    assert np.all(np.linalg.eigvalsh(covariance) > 0)


def test_bag_errors(bag_and_recording, tmp_path: Path, capsys) -> None:
    bag, recording = bag_and_recording
    base = ["track", "--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml"),
            "--out", str(tmp_path / "p.csv")]
    assert main([*base, "--left", f"{bag}:/nope", "--right", f"{bag}:/right/image_raw"]) == 2
    assert "has no topic /nope" in capsys.readouterr().err
    assert main([*base, "--left", str(bag), "--right", str(bag)]) == 2
    assert "name the image topic too" in capsys.readouterr().err
