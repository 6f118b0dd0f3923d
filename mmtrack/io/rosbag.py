"""ROS 2 bags (rosbag2: MCAP or SQLite3) in and out, through the pure-Python ``rosbags`` library.

In: ``--left BAG:TOPIC --right BAG:TOPIC`` reads ``sensor_msgs/Image`` or
``sensor_msgs/CompressedImage`` messages; each frame's time is its header stamp.
Out: ``--out FILE.bag`` writes a rosbag2 (MCAP) with one
``geometry_msgs/PoseWithCovarianceStamped`` topic per body, ``/mmtrack/<body>/pose``,
and ``/tf``, as the live publishers send them (:mod:`mmtrack.io.ros`).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np

from mmtrack.errors import InputFileError, MmtrackError
from mmtrack.io.ros import POSE_QOS_DEPTH, POSE_TYPE, TF_QOS_DEPTH, TF_TYPE, RosMessages, RosNames, stamp
from mmtrack.io.ros import typestore as _typestore


def is_bag(path: str | Path) -> bool:
    """A rosbag2 folder (it holds a metadata.yaml)."""
    path = Path(path)
    return path.is_dir() and (path / "metadata.yaml").exists()


def split_bag_topic(spec: str) -> tuple[Path, str] | None:
    """``BAG:TOPIC`` → (bag folder, topic), when BAG is a rosbag2 folder."""
    if ":" not in spec:
        return None
    bag, topic = spec.rsplit(":", 1)
    if not is_bag(bag) or not topic.startswith("/"):
        return None
    return Path(bag), topic


def image_from_message(message, path: str | Path) -> np.ndarray:
    """A numpy image from a sensor_msgs Image or CompressedImage."""
    if hasattr(message, "format"):  # CompressedImage
        image = cv2.imdecode(np.frombuffer(bytes(message.data), np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise InputFileError(path, f"a {message.format!r} compressed image does not decode")
        return image
    encoding = message.encoding.lower()
    channels = {"mono8": 1, "8uc1": 1, "bgr8": 3, "rgb8": 3, "8uc3": 3, "mono16": 1, "16uc1": 1, "bgra8": 4,
                "rgba8": 4}
    if encoding not in channels:
        raise InputFileError(path, f"image encoding {message.encoding!r} is not supported (mono8, bgr8, rgb8, mono16)")
    dtype = np.uint16 if "16" in encoding else np.uint8
    data = np.frombuffer(bytes(message.data), dtype=dtype)
    if dtype == np.uint16 and message.is_bigendian:
        data = data.byteswap()
    row = message.step // np.dtype(dtype).itemsize
    image = data.reshape(message.height, row)[:, : message.width * channels[encoding]]
    image = image.reshape(message.height, message.width, channels[encoding]) if channels[encoding] > 1 else image
    if encoding.startswith("rgb"):
        image = cv2.cvtColor(image, cv2.COLOR_RGBA2BGRA if channels[encoding] == 4 else cv2.COLOR_RGB2BGR)
    return np.ascontiguousarray(image)


class BagImageSource:
    """One camera's frames from one topic of a rosbag2, with header stamps as times."""

    has_stamps = True

    def __init__(self, bag: Path, topic: str) -> None:
        from rosbags.rosbag2 import Reader

        self.bag, self.topic = Path(bag), topic
        self.name = f"{bag}:{topic}"
        self.fps = None
        try:
            with Reader(self.bag) as reader:
                connections = [c for c in reader.connections if c.topic == topic]
                if not connections:
                    topics = ", ".join(sorted(c.topic for c in reader.connections))
                    raise InputFileError(self.bag, f"has no topic {topic} (it has: {topics})")
                self.count = sum(c.msgcount for c in connections)
        except InputFileError:
            raise
        except Exception as exc:  # rosbags raises its own error types for broken bags
            raise InputFileError(self.bag, f"cannot read as a ROS 2 bag: {exc}") from None

    def messages(self) -> Iterator[tuple[float, np.ndarray]]:
        from rosbags.rosbag2 import Reader

        store = _typestore()
        with Reader(self.bag) as reader:
            connections = [c for c in reader.connections if c.topic == self.topic]
            for connection, _, raw in reader.messages(connections=connections):
                message = store.deserialize_cdr(raw, connection.msgtype)
                stamp = message.header.stamp
                yield stamp.sec + 1e-9 * stamp.nanosec, image_from_message(message, self.bag)

    def frames(self) -> Iterator[np.ndarray]:
        for _, image in self.messages():
            yield image

    def timed_frames(self) -> Iterator[tuple[float | None, np.ndarray]]:
        yield from self.messages()


def write_image_bag(path: str | Path, frames: Iterable[tuple[float, np.ndarray | None, np.ndarray | None]],
                    left_topic: str = "/left/image_raw", right_topic: str = "/right/image_raw") -> None:
    """Write (t, left, right) frames as a rosbag2 of sensor_msgs/Image (mono8 or bgr8), as a camera driver would.

    An image given as None is not written: a frame that camera dropped.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = _typestore()
    Image = store.types["sensor_msgs/msg/Image"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    with Writer(Path(path), version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {topic: writer.add_connection(topic, Image.__msgtype__, typestore=store)
                       for topic in (left_topic, right_topic)}
        for t, left, right in frames:
            sec, nanosec = stamp(t)
            for topic, image, frame_id in ((left_topic, left, "left_camera_optical_frame"),
                                           (right_topic, right, "right_camera_optical_frame")):
                if image is None:
                    continue
                image = np.ascontiguousarray(image)
                channels = 1 if image.ndim == 2 else image.shape[2]
                message = Image(header=Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id),
                                height=image.shape[0], width=image.shape[1],
                                encoding="mono8" if channels == 1 else "bgr8", is_bigendian=0,
                                step=image.shape[1] * channels, data=image.reshape(-1))
                writer.write(connections[topic], int(round(t * 1e9)),
                             store.serialize_cdr(message, Image.__msgtype__))


def _qos(depth: int):
    """A reliable, volatile, keep-last QoS profile, as the publisher of the topic would offer it."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    forever = QosTime(sec=2147483647, nsec=4294967295)  # rmw's "infinite" duration, as ros2 bag writes it
    return Qos(history=QosHistory.KEEP_LAST, depth=depth, reliability=QosReliability.RELIABLE,
               durability=QosDurability.VOLATILE, deadline=forever, lifespan=forever,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=forever,
               avoid_ros_namespace_conventions=False)


class BagPoseSink:
    """Writes estimates as a rosbag2 (MCAP): a PoseWithCovarianceStamped topic per body, and /tf.

    Topics, frames and messages are those of the live publishers (:mod:`mmtrack.io.ros`).
    The bag is written as metadata version 8, whose ``offered_qos_profiles`` is
    a YAML string: ROS 2 Humble's ``ros2 bag info`` and ``play`` read it (version 9,
    Jazzy's, makes it a list, which Humble cannot parse).
    """

    def __init__(self, path: str | Path, bodies: list[str], names: RosNames | None = None) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        if self.path.exists():
            raise MmtrackError(f"{self.path}: already exists (a ROS 2 bag is a new folder)")
        self.messages = RosMessages(names or RosNames())
        self.bodies = list(bodies)
        try:
            self.writer = Writer(self.path, version=8, storage_plugin=StoragePlugin.MCAP)
            self.writer.open()
        except Exception as exc:
            raise MmtrackError(f"{self.path}: cannot write a ROS 2 bag: {exc}") from None
        store = self.messages.store
        names = self.messages.names
        self.connections = {
            names.pose_topic(body): self.writer.add_connection(names.pose_topic(body), POSE_TYPE, typestore=store,
                                                                offered_qos_profiles=[_qos(POSE_QOS_DEPTH)])
            for body in self.bodies}
        self.connections[names.tf_topic] = self.writer.add_connection(names.tf_topic, TF_TYPE, typestore=store,
                                                                      offered_qos_profiles=[_qos(TF_QOS_DEPTH)])

    def write(self, estimates: Iterable) -> None:
        for topic, t, data in self.messages.frame(estimates, self.bodies):
            self.writer.write(self.connections[topic], int(round(t * 1e9)), data)

    def close(self) -> None:
        self.writer.close()

    @property
    def paths(self) -> list[Path]:
        return [self.path]

    def __enter__(self) -> BagPoseSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
