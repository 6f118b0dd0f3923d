"""ROS 2's conventions for our poses, shared by the bag writer and the live publishers.

One place says what a pose is called on ROS (topic, frames, stamp) and what it
carries, so that ``--out FILE.bag``, ``--publish ros2`` and ``--publish foxglove``
put the same messages on the same topics:

- ``/<namespace>/<body>/pose``: ``geometry_msgs/PoseWithCovarianceStamped`` in
  ``frame_id`` (the left camera), the covariance row-major as the CSV's (the
  contract's order is ROS's);
- ``/tf``: ``tf2_msgs/TFMessage``, one ``TransformStamped`` from ``frame_id``
  to each body's ``child_frame`` per frame.

Only valid estimates go out: a ROS message has no flag for a coasting
prediction. Stamps are the frames' capture times, never the time of sending.
Messages are built with ``rosbags``' Humble type store and serialised as CDR.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from mmtrack.config import PublishConfig
from mmtrack.io.poses import PoseLike

POSE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
TF_TYPE = "tf2_msgs/msg/TFMessage"

#: ROS 2's default publisher QoS (rmw_qos_profile_default) and tf2's TransformBroadcaster's (depth 100)
POSE_QOS_DEPTH = 10
TF_QOS_DEPTH = 100

_NOT_IN_A_NAME = re.compile(r"[^A-Za-z0-9_/]")


def ros_name(text: str) -> str:
    """A ROS graph name from a body or namespace name: letters, digits, '_' and '/' only."""
    name = _NOT_IN_A_NAME.sub("_", text.strip("/ "))
    return f"_{name}" if name[:1].isdigit() else name


def stamp(t: float) -> tuple[int, int]:
    """``builtin_interfaces/Time`` (sec, nanosec) of ``t`` seconds; nanosec always in [0, 1e9)."""
    nanoseconds = int(round(t * 1e9))
    return nanoseconds // 1_000_000_000, nanoseconds % 1_000_000_000


def published(estimates: Iterable[PoseLike], bodies: Sequence[str]) -> list[PoseLike]:
    """The estimates that go out on ROS: valid ones (no message field says "coasting"), of known bodies."""
    return [e for e in estimates if e.valid and e.body in bodies]


def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


@dataclass(frozen=True)
class RosNames:
    """Topic and frame names for every body."""

    namespace: str = PublishConfig.namespace
    frame_id: str = PublishConfig.frame_id
    child_frame: str = PublishConfig.child_frame

    @classmethod
    def from_config(cls, config: PublishConfig) -> RosNames:
        return cls(config.namespace, config.frame_id, config.child_frame)

    def pose_topic(self, body: str) -> str:
        return f"/{ros_name(self.namespace)}/{ros_name(body)}/pose"

    def child(self, body: str) -> str:
        return self.child_frame.replace("{body}", body)

    tf_topic = "/tf"


class RosMessages:
    """Builds and serialises our estimates as ROS 2 messages (CDR, little-endian)."""

    def __init__(self, names: RosNames) -> None:
        self.names = names
        self.store = typestore()
        types = self.store.types
        self._pose_type = types[POSE_TYPE]
        self._pose_cov = types["geometry_msgs/msg/PoseWithCovariance"]
        self._pose = types["geometry_msgs/msg/Pose"]
        self._point = types["geometry_msgs/msg/Point"]
        self._quaternion = types["geometry_msgs/msg/Quaternion"]
        self._vector = types["geometry_msgs/msg/Vector3"]
        self._transform = types["geometry_msgs/msg/Transform"]
        self._transform_stamped = types["geometry_msgs/msg/TransformStamped"]
        self._tf_type = types[TF_TYPE]
        self._header = types["std_msgs/msg/Header"]
        self._time = types["builtin_interfaces/msg/Time"]

    def definition(self, msgtype: str) -> str:
        """The ``.msg`` definition text (with its dependencies) that ROS tools use as a schema."""
        return self.store.generate_msgdef(msgtype, ros_version=2)[0]

    def _header_of(self, t: float):
        sec, nanosec = stamp(t)
        return self._header(stamp=self._time(sec=sec, nanosec=nanosec), frame_id=self.names.frame_id)

    def pose(self, e: PoseLike):
        x, y, z = (float(v) for v in e.position)
        qx, qy, qz, qw = (float(v) for v in e.quaternion)
        pose = self._pose(position=self._point(x=x, y=y, z=z), orientation=self._quaternion(x=qx, y=qy, z=qz, w=qw))
        return self._pose_type(header=self._header_of(e.t), pose=self._pose_cov(
            pose=pose, covariance=np.asarray(e.covariance, dtype=np.float64).reshape(36).copy()))

    def tf(self, estimates: Sequence[PoseLike]):
        transforms = []
        for e in estimates:
            x, y, z = (float(v) for v in e.position)
            qx, qy, qz, qw = (float(v) for v in e.quaternion)
            transforms.append(self._transform_stamped(
                header=self._header_of(e.t), child_frame_id=self.names.child(e.body),
                transform=self._transform(translation=self._vector(x=x, y=y, z=z),
                                          rotation=self._quaternion(x=qx, y=qy, z=qz, w=qw))))
        return self._tf_type(transforms=transforms)

    def serialize(self, message) -> bytes:
        return bytes(self.store.serialize_cdr(message, message.__msgtype__))

    def frame(self, estimates: Iterable[PoseLike], bodies: Sequence[str]) -> list[tuple[str, float, bytes]]:
        """One frame's messages as (topic, stamp seconds, CDR bytes): a pose per valid body, then one /tf."""
        valid = published(estimates, bodies)
        out = [(self.names.pose_topic(e.body), e.t, self.serialize(self.pose(e))) for e in valid]
        if valid:
            out.append((self.names.tf_topic, valid[0].t, self.serialize(self.tf(valid))))
        return out
