"""ROS 2 bags: stereo images in, PoseWithCovarianceStamped out (written and read back with rosbags)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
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


def _messages(bag: Path) -> dict[str, list]:
    store = get_typestore(Stores.ROS2_HUMBLE)
    with Reader(bag) as reader:
        out: dict[str, list] = {c.topic: [] for c in reader.connections}
        for connection, _, raw in reader.messages():
            out[connection.topic].append(store.deserialize_cdr(raw, connection.msgtype))
    return out


def _xyz(point) -> list[float]:
    return [point.x, point.y, point.z]


def test_track_reads_a_bag_and_writes_one(bag_and_recording, tmp_path: Path) -> None:
    bag, recording = bag_and_recording
    out = tmp_path / "poses.bag"
    args = ["track", "--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml"),
            "--left", f"{bag}:/left/image_raw", "--right", f"{bag}:/right/image_raw", "--out", str(out)]
    assert main(args) == 0
    truth = read_pose_csv(recording / "truth.csv")["plate4"]
    messages = _messages(out)
    assert list(messages) == ["/mmtrack/plate4/pose", "/tf"]
    poses, tfs = messages["/mmtrack/plate4/pose"], messages["/tf"]
    assert len(poses) == len(tfs) == 20
    first = poses[0]
    assert first.header.frame_id == "left_camera_optical_frame"  # REP 103's optical frame: z forward, as ours
    assert first.header.stamp.sec == 1_700_000_000  # the images' own stamps
    position = np.array([_xyz(m.pose.pose.position) for m in poses])
    assert np.abs(position - truth.position).max() < 0.005
    covariance = np.asarray(first.pose.covariance).reshape(6, 6)
    assert np.all(np.linalg.eigvalsh(covariance) > 0)
    # /tf carries the same pose, from the camera frame to the body's frame, with the same stamp
    for pose, tf in zip(poses, tfs, strict=True):
        (transform,) = tf.transforms
        assert (transform.header.frame_id, transform.child_frame_id) == ("left_camera_optical_frame", "plate4")
        assert (transform.header.stamp.sec, transform.header.stamp.nanosec) == \
            (pose.header.stamp.sec, pose.header.stamp.nanosec)
        assert _xyz(transform.transform.translation) == _xyz(pose.pose.pose.position)
        assert [transform.transform.rotation.w, transform.transform.rotation.x] == \
            [pose.pose.pose.orientation.w, pose.pose.pose.orientation.x]


def test_bag_metadata_is_what_humble_reads(bag_and_recording, tmp_path: Path) -> None:
    """ROS 2 Humble's rosbag2 (0.15) reads metadata versions up to 8 with offered_qos_profiles a YAML string;
    Jazzy's version 9 makes it a list, which Humble's yaml-cpp decode cannot take as a string."""
    bag, recording = bag_and_recording
    out = tmp_path / "poses.bag"
    config = tmp_path / "tracker.yaml"
    config.write_text("publish:\n  namespace: robot1/mocap\n  frame_id: cam_left\n  child_frame: mocap_{body}\n")
    assert main(["track", "--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml"),
                 "--left", f"{bag}:/left/image_raw", "--right", f"{bag}:/right/image_raw", "--out", str(out),
                 "--config", str(config)]) == 0
    info = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 8
    assert info["storage_identifier"] == "mcap"
    assert info["message_count"] == 40
    assert info["duration"]["nanoseconds"] > 0
    assert info["starting_time"]["nanoseconds_since_epoch"] >= 1_700_000_000 * 10**9
    assert info["relative_file_paths"] and info["files"]
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert set(topics) == {"/robot1/mocap/plate4/pose", "/tf"}
    for entry in topics.values():
        meta = entry["topic_metadata"]
        assert meta["serialization_format"] == "cdr" and entry["message_count"] == 20
        assert isinstance(meta["offered_qos_profiles"], str)
        (profile,) = yaml.safe_load(meta["offered_qos_profiles"])
        assert profile["reliability"] in (1, "reliable") and profile["durability"] in (2, "volatile")
    assert topics["/tf"]["topic_metadata"]["type"] == "tf2_msgs/msg/TFMessage"
    messages = _messages(out)
    assert messages["/robot1/mocap/plate4/pose"][0].header.frame_id == "cam_left"
    assert messages["/tf"][0].transforms[0].child_frame_id == "mocap_plate4"


def test_bag_topics_that_each_dropped_a_frame_are_paired_by_stamp(tmp_path: Path, capsys) -> None:
    """Pairing by order shifts every pair after a drop; by stamp, only the dropped frames are lost."""
    scenario = get_scenario("occlusion")
    recording = write_recording(scenario, tmp_path / "rec", seed=3, frames=24, rgb=False)
    frames = [(1.7e9 + f.t, None if f.index == 5 else f.left, None if f.index in (11, 12) else f.right)
              for f in render_frames(scenario, seed=3, frames=24)]
    write_image_bag(tmp_path / "dropped", frames)
    out = tmp_path / "poses.csv"
    assert main(["track", "--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml"),
                 "--left", f"{tmp_path / 'dropped'}:/left/image_raw",
                 "--right", f"{tmp_path / 'dropped'}:/right/image_raw", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "21 pairs; dropped 2 left and 1 right frames without a partner" in err
    poses = read_pose_csv(out)["plate4"]
    truth = read_pose_csv(recording / "truth.csv")["plate4"]
    kept = [k for k in range(24) if k not in (5, 11, 12)]
    assert len(poses) == 21 and poses.valid.all()
    np.testing.assert_allclose(poses.t, truth.t[kept] + 1.7e9, atol=1e-6)
    assert np.abs(poses.position - truth.position[kept]).max() < 0.005


def test_bag_errors(bag_and_recording, tmp_path: Path, capsys) -> None:
    bag, recording = bag_and_recording
    base = ["track", "--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml"),
            "--out", str(tmp_path / "p.csv")]
    assert main([*base, "--left", f"{bag}:/nope", "--right", f"{bag}:/right/image_raw"]) == 2
    assert "has no topic /nope" in capsys.readouterr().err
    assert main([*base, "--left", str(bag), "--right", str(bag)]) == 2
    assert "name the image topic too" in capsys.readouterr().err
    poses_bag = tmp_path / "poses.bag"
    assert main([*base[:-1], str(poses_bag), "--left", f"{bag}:/left/image_raw",
                 "--right", f"{bag}:/right/image_raw"]) == 0
    capsys.readouterr()
    assert main([*base, "--left", f"{poses_bag}:/tf", "--right", f"{bag}:/right/image_raw"]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "topic /tf holds tf2_msgs/msg/TFMessage, not images" in error[0], error


def test_stamps_before_1970_are_refused_for_a_bag_and_what_came_before_is_kept(bag_and_recording, tmp_path: Path,
                                                                               capsys) -> None:
    """Zero-based stamps shifted back 0.2 s: the first frames are refused one line, the bag stays readable."""
    _, recording = bag_and_recording
    stamps = tmp_path / "stamps.csv"
    rows = (recording / "stamps.csv").read_text().splitlines()
    stamps.write_text("\n".join([rows[0], *(f"{f},{float(t) - 0.2!r}" for f, t in
                                            (row.split(",") for row in rows[1:]))]) + "\n")
    out = tmp_path / "poses.bag"
    assert main(["track", "--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml"),
                 "--left", str(recording / "left"), "--right", str(recording / "right"), "--stamps", str(stamps),
                 "--out", str(out)]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "cannot go in a ROS 2 bag" in error[0] and str(out) in error[0], error
    assert all(len(v) == 0 for v in _messages(out).values())  # readable, and empty: the first stamp was refused


def _pose_estimate(k: int):
    from types import SimpleNamespace

    return SimpleNamespace(t=1.7e9 + k / 30, body="plate", valid=True, position=np.array([0.1, 0.2, 1e-3 * k]),
                           quaternion=np.array([0.0, 0.0, 0.0, 1.0]), covariance=1e-6 * np.eye(6))


def test_a_full_disk_leaves_a_readable_bag_of_every_sealed_second(tmp_path: Path) -> None:
    """A file-size limit stands in for a full disk: the MCAP is cut back to its last sealed chunk and ended,
    and metadata.yaml agrees with what is in it."""
    import subprocess
    import sys

    out = tmp_path / "poses.bag"
    script = f"""
import resource, sys
resource.setrlimit(resource.RLIMIT_FSIZE, (60_000, 60_000))
from mmtrack.errors import MmtrackError
from mmtrack.io.rosbag import BagPoseSink
from tests.test_rosbag import _pose_estimate
try:
    with BagPoseSink({str(out)!r}, ["plate"], chunk_seconds=1.0) as sink:
        for k in range(3000):
            sink.write([_pose_estimate(k)])
except MmtrackError as exc:
    print(exc, file=sys.stderr)
    sys.exit(2)
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                            cwd=Path(__file__).resolve().parents[1])
    assert result.returncode == 2, result.stderr
    error = result.stderr.strip().splitlines()
    assert len(error) == 1 and "cannot write" in error[0] and "kept in a readable bag" in error[0], error
    kept = int(error[0].split("the ")[-1].split(" frames")[0])
    messages = _messages(out)
    poses = messages["/mmtrack/plate/pose"]
    assert kept >= 30 and len(poses) == len(messages["/tf"]) == kept  # whole seconds, nothing half-written
    z = [m.pose.pose.position.z for m in poses]
    np.testing.assert_allclose(z, 1e-3 * np.arange(kept))
    metadata = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["message_count"] == 2 * kept
