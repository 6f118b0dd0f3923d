"""ROS 2 bags (rosbag2: MCAP or SQLite3) in and out, through the pure-Python ``rosbags`` library.

In: ``--left BAG:TOPIC --right BAG:TOPIC`` reads ``sensor_msgs/Image`` or
``sensor_msgs/CompressedImage`` messages; each frame's time is its header stamp.
Out: ``--out FILE.bag`` writes a rosbag2 (MCAP) with one
``geometry_msgs/PoseWithCovarianceStamped`` topic per body, ``/mmtrack/<body>/pose``,
in the frame ``left_camera``. The contract's covariance order is ROS's, so it is
copied as it is. Only valid estimates are written (a ROS message has no
``valid`` flag to carry a coasting prediction).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np

from mmtrack.errors import InputFileError, MmtrackError

FRAME_ID = "left_camera"


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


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


def write_image_bag(path: str | Path, frames: Iterable[tuple[float, np.ndarray, np.ndarray]],
                    left_topic: str = "/left/image_raw", right_topic: str = "/right/image_raw") -> None:
    """Write (t, left, right) frames as a rosbag2 of sensor_msgs/Image (mono8 or bgr8), as a camera driver would."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = _typestore()
    Image = store.types["sensor_msgs/msg/Image"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    with Writer(Path(path), version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {topic: writer.add_connection(topic, Image.__msgtype__, typestore=store)
                       for topic in (left_topic, right_topic)}
        for t, left, right in frames:
            stamp = Time(sec=int(np.floor(t)), nanosec=int(round((t - np.floor(t)) * 1e9)))
            for topic, image, frame_id in ((left_topic, left, "left_camera"), (right_topic, right, "right_camera")):
                image = np.ascontiguousarray(image)
                channels = 1 if image.ndim == 2 else image.shape[2]
                message = Image(header=Header(stamp=stamp, frame_id=frame_id), height=image.shape[0],
                                width=image.shape[1], encoding="mono8" if channels == 1 else "bgr8", is_bigendian=0,
                                step=image.shape[1] * channels, data=image.reshape(-1))
                writer.write(connections[topic], int(round(t * 1e9)),
                             store.serialize_cdr(message, Image.__msgtype__))


class BagPoseSink:
    """Writes estimates as geometry_msgs/PoseWithCovarianceStamped, one topic per body."""

    def __init__(self, path: str | Path, bodies: list[str], frame_id: str = FRAME_ID) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        if self.path.exists():
            raise MmtrackError(f"{self.path}: already exists (a ROS 2 bag is a new folder)")
        self.store = _typestore()
        self.frame_id = frame_id
        types = self.store.types
        self.Message = types["geometry_msgs/msg/PoseWithCovarianceStamped"]
        self.PoseWithCovariance = types["geometry_msgs/msg/PoseWithCovariance"]
        self.Pose = types["geometry_msgs/msg/Pose"]
        self.Point = types["geometry_msgs/msg/Point"]
        self.Quaternion = types["geometry_msgs/msg/Quaternion"]
        self.Header = types["std_msgs/msg/Header"]
        self.Time = types["builtin_interfaces/msg/Time"]
        try:
            self.writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
            self.writer.open()
        except Exception as exc:
            raise MmtrackError(f"{self.path}: cannot write a ROS 2 bag: {exc}") from None
        self.connections = {body: self.writer.add_connection(f"/mmtrack/{body}/pose", self.Message.__msgtype__,
                                                             typestore=self.store) for body in bodies}

    def write(self, estimates: Iterable) -> None:
        for e in estimates:
            if not e.valid or e.body not in self.connections:
                continue
            seconds = int(np.floor(e.t))
            stamp = self.Time(sec=seconds, nanosec=int(round((e.t - seconds) * 1e9)))
            x, y, z = (float(v) for v in e.position)
            qx, qy, qz, qw = (float(v) for v in e.quaternion)
            pose = self.Pose(position=self.Point(x=x, y=y, z=z), orientation=self.Quaternion(x=qx, y=qy, z=qz, w=qw))
            message = self.Message(
                header=self.Header(stamp=stamp, frame_id=self.frame_id),
                pose=self.PoseWithCovariance(pose=pose, covariance=np.asarray(e.covariance, dtype=np.float64).ravel()),
            )
            self.writer.write(self.connections[e.body], int(round(e.t * 1e9)),
                              self.store.serialize_cdr(message, self.Message.__msgtype__))

    def close(self) -> None:
        self.writer.close()

    @property
    def paths(self) -> list[Path]:
        return [self.path]

    def __enter__(self) -> BagPoseSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
