"""A ROS 2 subscriber without ROS: a cyclonedds reader of our pose and /tf topics, run in its own process.

    python -m tests.peers.ros2_listener TOPIC_POSE SECONDS

Prints "ready" once its readers exist, then one JSON line per message received
(pose messages and /tf); exits once nothing has come for a second after the
first message, or after SECONDS.
"""

from __future__ import annotations

import json
import sys
import time

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from mmtrack.io.ros2_types import PoseWithCovarianceStamped, TFMessage


def main() -> None:
    pose_topic, seconds = sys.argv[1], float(sys.argv[2])
    participant = DomainParticipant(0)
    # what an rclpy subscription with the default profile asks for
    qos = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(1000),
              Policy.Durability.Volatile)
    poses = DataReader(participant, Topic(participant, pose_topic, PoseWithCovarianceStamped), qos)
    tfs = DataReader(participant, Topic(participant, "rt/tf", TFMessage), qos)
    print("ready", flush=True)
    deadline = time.monotonic() + seconds
    last = None
    while time.monotonic() < deadline and (last is None or time.monotonic() - last < 1.0):
        for sample in poses.take(N=100):
            p = sample.pose.pose
            print(json.dumps({"topic": "pose", "sec": sample.header.stamp.sec, "nanosec": sample.header.stamp.nanosec,
                              "frame_id": sample.header.frame_id,
                              "position": [p.position.x, p.position.y, p.position.z],
                              "quaternion": [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w],
                              "covariance": list(sample.pose.covariance)}), flush=True)
            last = time.monotonic()
        for sample in tfs.take(N=100):
            print(json.dumps({"topic": "tf", "transforms": [
                {"frame_id": t.header.frame_id, "child": t.child_frame_id, "sec": t.header.stamp.sec,
                 "nanosec": t.header.stamp.nanosec,
                 "translation": [t.transform.translation.x, t.transform.translation.y, t.transform.translation.z]}
                for t in sample.transforms]}), flush=True)
            last = time.monotonic()
        time.sleep(0.005)


if __name__ == "__main__":
    main()
