"""Poses out, live: ROS 2 over DDS (``--publish ros2``) and a Foxglove WebSocket (``--publish foxglove``).

Both send what a ROS 2 bag of ours holds (:mod:`mmtrack.io.ros`): each valid
pose as ``geometry_msgs/PoseWithCovarianceStamped`` on ``/<namespace>/<body>/pose``,
stamped with the frame's capture time, and ``/tf`` from the left camera's frame
to each body.

ROS 2 needs no ROS install on this side: the ``cyclonedds`` binding writes the
DDS topics ROS 2 uses (``rt/...``, types ``pkg::msg::dds_::Type_``) with ROS 2's
default QoS (reliable, volatile, keep last 10; 100 for /tf, as tf2's
broadcaster), on the domain ``ROS_DOMAIN_ID`` names (default 0). Foxglove gets
the same CDR bytes on channels with ``ros2msg`` schemas, so its 3-D panel shows
the poses with their covariance.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Sequence

from mmtrack.config import PublishConfig
from mmtrack.errors import MmtrackError, need
from mmtrack.io.poses import PoseLike
from mmtrack.io.ros import POSE_QOS_DEPTH, POSE_TYPE, TF_QOS_DEPTH, TF_TYPE, RosMessages, RosNames, published, stamp

#: how long a publisher lets queued messages go out before it closes
FLUSH_S = 0.25


class Ros2Publisher:
    """Publishes estimates to ROS 2 over DDS (see the module's notes)."""

    def __init__(self, bodies: Sequence[str], config: PublishConfig | None = None,
                 domain_id: int | None = None) -> None:
        need("cyclonedds", "ros", "--publish ros2")
        from cyclonedds.core import Policy, Qos
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.topic import Topic
        from cyclonedds.util import duration

        from mmtrack.io import ros2_types as msg

        self.msg = msg
        config = config or PublishConfig()
        self.names = RosNames.from_config(config)
        self.bodies = list(bodies)
        if domain_id is None:
            text = os.environ.get("ROS_DOMAIN_ID", "0") or "0"
            if not text.isdigit() or int(text) > 232:
                raise MmtrackError(f"ROS_DOMAIN_ID must be an integer from 0 to 232, got {text!r}")
            domain_id = int(text)
        self.participant = DomainParticipant(domain_id)

        def qos(depth: int):
            return Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(depth),
                       Policy.Durability.Volatile)

        self.pose_writers: dict[str, DataWriter] = {}
        for body in self.bodies:
            topic = Topic(self.participant, msg.dds_topic(self.names.pose_topic(body)), msg.PoseWithCovarianceStamped)
            self.pose_writers[body] = DataWriter(self.participant, topic, qos(POSE_QOS_DEPTH))
        tf_topic = Topic(self.participant, msg.dds_topic(self.names.tf_topic), msg.TFMessage)
        self.tf_writer = DataWriter(self.participant, tf_topic, qos(TF_QOS_DEPTH))
        writers = [*self.pose_writers.values(), self.tf_writer]
        # DDS discovery takes some 100 ms, and a volatile writer drops what it writes before it has found a reader
        _wait_until(lambda: all(w.get_matched_subscriptions() for w in writers), config.wait_for_subscribers)

    def _header(self, t: float):
        sec, nanosec = stamp(t)
        return self.msg.Header(stamp=self.msg.Time(sec=sec, nanosec=nanosec), frame_id=self.names.frame_id)

    def _pose(self, e: PoseLike):
        m = self.msg
        x, y, z = (float(v) for v in e.position)
        qx, qy, qz, qw = (float(v) for v in e.quaternion)
        return m.Pose(position=m.Point(x=x, y=y, z=z), orientation=m.Quaternion(x=qx, y=qy, z=qz, w=qw))

    def write(self, estimates: Iterable[PoseLike]) -> None:
        m = self.msg
        valid = published(estimates, self.bodies)
        for e in valid:
            covariance = [float(v) for v in list(e.covariance.reshape(36))]
            self.pose_writers[e.body].write(m.PoseWithCovarianceStamped(
                header=self._header(e.t), pose=m.PoseWithCovariance(pose=self._pose(e), covariance=covariance)))
        if valid:
            transforms = []
            for e in valid:
                pose = self._pose(e)
                transforms.append(m.TransformStamped(
                    header=self._header(e.t), child_frame_id=self.names.child(e.body),
                    transform=m.Transform(translation=m.Vector3(x=pose.position.x, y=pose.position.y,
                                                                z=pose.position.z), rotation=pose.orientation)))
            self.tf_writer.write(m.TFMessage(transforms=transforms))

    def close(self) -> None:
        # reliable writers hand what is queued to the readers before the participant goes
        time.sleep(FLUSH_S)
        self.participant = None  # type: ignore[assignment]  # released: the DDS entities go with it
        self.pose_writers = {}


class FoxglovePublisher:
    """Serves estimates on a Foxglove WebSocket (foxglove-sdk): the ROS 2 messages, CDR-encoded."""

    def __init__(self, bodies: Sequence[str], config: PublishConfig | None = None) -> None:
        need("foxglove", "live", "--publish foxglove")
        import foxglove
        from foxglove.websocket import ServerListener

        config = config or PublishConfig()
        self.messages = RosMessages(RosNames.from_config(config))
        self.bodies = list(bodies)
        self.context = foxglove.Context()
        subscribed: set[str] = set()

        class Subscriptions(ServerListener):
            def on_subscribe(self, client, channel) -> None:
                subscribed.add(channel.topic)

        try:
            self.server = foxglove.start_server(name="mmtrack", host=config.foxglove_host, port=config.foxglove_port,
                                                context=self.context, server_listener=Subscriptions())
        except Exception as exc:  # the SDK raises its own error for a port in use
            raise MmtrackError(f"--publish foxglove: cannot serve on {config.foxglove_host}:{config.foxglove_port}: "
                               f"{exc}") from None
        names = self.messages.names

        def channel(topic: str, msgtype: str):
            schema = foxglove.Schema(name=msgtype, encoding="ros2msg",
                                     data=self.messages.definition(msgtype).encode())
            return foxglove.Channel(topic, message_encoding="cdr", schema=schema, context=self.context)

        self.channels = {names.pose_topic(b): channel(names.pose_topic(b), POSE_TYPE) for b in self.bodies}
        self.channels[names.tf_topic] = channel(names.tf_topic, TF_TYPE)
        _wait_until(lambda: subscribed >= set(self.channels), config.wait_for_subscribers)

    @property
    def port(self) -> int:
        return self.server.port

    def write(self, estimates: Iterable[PoseLike]) -> None:
        for topic, t, data in self.messages.frame(estimates, self.bodies):
            self.channels[topic].log(data, log_time=int(round(t * 1e9)))

    def close(self) -> None:
        # the server sends from its own thread; stopping at once can cut off the last frame's messages
        time.sleep(FLUSH_S)
        self.server.stop()


def _wait_until(done, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while not done() and time.monotonic() < deadline:
        time.sleep(0.01)


def open_publisher(kind: str, bodies: Sequence[str], config: PublishConfig):
    if kind == "ros2":
        return Ros2Publisher(bodies, config)
    if kind == "foxglove":
        return FoxglovePublisher(bodies, config)
    raise MmtrackError(f"--publish must be ros2 or foxglove, got {kind!r}")
