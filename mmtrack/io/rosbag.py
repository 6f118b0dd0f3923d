"""ROS 2 bags (rosbag2: MCAP or SQLite3) in and out, through the pure-Python ``rosbags`` library.

In: ``--left BAG:TOPIC --right BAG:TOPIC`` reads ``sensor_msgs/Image`` or
``sensor_msgs/CompressedImage`` messages; each frame's time is its header stamp.
Out: ``--out FILE.bag`` writes a rosbag2 (MCAP) with one
``geometry_msgs/PoseWithCovarianceStamped`` topic per body, ``/mmtrack/<body>/pose``,
and ``/tf``, as the live publishers send them (:mod:`mmtrack.io.ros`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np

from mmtrack.errors import InputFileError, MmtrackError
from mmtrack.io.poses import PoseLike
from mmtrack.io.ros import POSE_QOS_DEPTH, POSE_TYPE, TF_QOS_DEPTH, TF_TYPE, RosMessages, RosNames, stamp
from mmtrack.io.ros import typestore as _typestore

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")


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
        decoded = cv2.imdecode(np.frombuffer(bytes(message.data), np.uint8), cv2.IMREAD_UNCHANGED)
        if decoded is None:
            raise InputFileError(path, f"a {message.format!r} compressed image does not decode")
        return np.asarray(decoded)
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
    image: np.ndarray = data.reshape(message.height, row)[:, : message.width * channels[encoding]]
    image = image.reshape(message.height, message.width, channels[encoding]) if channels[encoding] > 1 else image
    if encoding.startswith("rgb"):
        image = np.asarray(cv2.cvtColor(image, cv2.COLOR_RGBA2BGRA if channels[encoding] == 4 else cv2.COLOR_RGB2BGR))
    return np.ascontiguousarray(image)


class BagImageSource:
    """One camera's frames from one topic of a rosbag2, with header stamps as times."""

    has_stamps = True

    def __init__(self, bag: Path, topic: str) -> None:
        from rosbags.rosbag2 import Reader

        self.bag, self.topic = Path(bag), topic
        self.name = f"{bag}:{topic}"
        self.fps: float | None = None
        self.count: int | None = None
        try:
            with Reader(self.bag) as reader:
                connections = [c for c in reader.connections if c.topic == topic]
                if not connections:
                    topics = ", ".join(sorted(c.topic for c in reader.connections))
                    raise InputFileError(self.bag, f"has no topic {topic} (it has: {topics})")
                wrong = sorted({c.msgtype for c in connections} - set(IMAGE_TYPES))
                if wrong:
                    raise InputFileError(self.bag, f"topic {topic} holds {', '.join(wrong)}, not images "
                                                   f"({' or '.join(IMAGE_TYPES)})")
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


# An MCAP footer with no summary section, then the closing magic. Readers (rosbags, ros2 bag) then scan
# the chunks themselves: it is what ends a bag that could not be closed normally.
MCAP_FOOTER_WITHOUT_SUMMARY = b"\x02" + (20).to_bytes(8, "little") + bytes(20) + b"\x89MCAP\x30\r\n"


@dataclasses.dataclass
class _SealedBag:
    """What of a bag is on disk and whole: its MCAP up to ``offset``, and the counts that go with it."""

    offset: int
    frames: int
    counts: dict[int, int]
    min_timestamp: int
    max_timestamp: int


class _AlreadyEnded:
    """Stands in for the MCAP storage once its file has been ended by hand: rosbags' Writer.close then
    writes only metadata.yaml."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def close(self, version: int, metadata: str) -> None:
        pass


class BagPoseSink:
    """Writes estimates as a rosbag2 (MCAP): a PoseWithCovarianceStamped topic per body, and /tf.

    Topics, frames and messages are those of the live publishers (:mod:`mmtrack.io.ros`).
    The bag is written as metadata version 8, whose ``offered_qos_profiles`` is
    a YAML string: ROS 2 Humble's ``ros2 bag info`` and ``play`` read it (version 9,
    Jazzy's, makes it a list, which Humble cannot parse).

    rosbags keeps messages in memory until a chunk reaches 1 MB (a minute of poses), so the sink seals a
    chunk every ``chunk_seconds`` of stream time. On a write error (a full disk) the MCAP is cut back to
    its last sealed chunk and ended, and metadata.yaml is written for what was kept: the bag stays
    readable, and at most ``chunk_seconds`` of poses are lost.
    """

    def __init__(self, path: str | Path, bodies: list[str], names: RosNames | None = None,
                 chunk_seconds: float = 1.0) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        if self.path.exists():
            raise MmtrackError(f"{self.path}: already exists (a ROS 2 bag is a new folder)")
        self.messages = RosMessages(names or RosNames())
        self.bodies = list(bodies)
        self.chunk_seconds = float(chunk_seconds)
        self.frames = 0
        self._chunk_start: float | None = None
        self._ended = False
        try:
            self.writer = Writer(self.path, version=8, storage_plugin=StoragePlugin.MCAP)
            self.writer.open()
            store = self.messages.store
            names = self.messages.names
            self.connections = {
                names.pose_topic(body): self.writer.add_connection(names.pose_topic(body), POSE_TYPE,
                                                                    typestore=store,
                                                                    offered_qos_profiles=[_qos(POSE_QOS_DEPTH)])
                for body in self.bodies}
            self.connections[names.tf_topic] = self.writer.add_connection(
                names.tf_topic, TF_TYPE, typestore=store, offered_qos_profiles=[_qos(TF_QOS_DEPTH)])
            self._sealed = self._seal()  # the schemas and channels, on disk before the first pose
        except Exception as exc:
            raise MmtrackError(f"{self.path}: cannot write a ROS 2 bag: {exc}") from None

    def write(self, estimates: Iterable[PoseLike]) -> None:
        """One frame's messages; a stamp a bag cannot hold (before 1970) is refused before anything is written."""
        messages = self.messages.frame(estimates, self.bodies)
        for _, t, _ in messages:
            if not (math.isfinite(t) and t >= 0):
                raise MmtrackError(f"{self.path}: stamp {t!r} s cannot go in a ROS 2 bag (times there are "
                                   "nanoseconds since 1970); write CSV or TUM, or give stamps in epoch seconds")
        try:
            for topic, t, data in messages:
                self.writer.write(self.connections[topic], int(round(t * 1e9)), data)
            self.frames += 1
            if messages:
                self._chunk_start = messages[0][1] if self._chunk_start is None else self._chunk_start
                if messages[-1][1] - self._chunk_start >= self.chunk_seconds:
                    self._sealed = self._seal()
                    self._chunk_start = None
        except OSError as exc:
            self._salvage()
            raise MmtrackError(f"{self.path}: cannot write: {exc.strerror}; the {self._sealed.frames} frames "
                               "before are kept in a readable bag") from None

    def _seal(self) -> _SealedBag:
        storage: Any = self.writer.storage  # rosbags' MCAP writer: its chunk and buffer have no public API
        if storage.chunk.bio.tell():
            storage.close_chunk()
        storage.bio.flush()
        return _SealedBag(storage.bio.tell(), self.frames, dict(self.writer.counts), self.writer.min_timestamp,
                          self.writer.max_timestamp)

    def _salvage(self) -> None:
        """Cut the MCAP back to its last sealed chunk, end it, and write metadata.yaml for what is kept."""
        if self._ended:
            return
        self._ended = True
        storage: Any = self.writer.storage
        try:
            storage.bio.close()
        except OSError:
            pass  # its buffer could not be written either: the file is cut back below
        sealed = self._sealed
        with contextlib.suppress(OSError):
            os.truncate(storage.path, sealed.offset)
            with storage.path.open("ab") as handle:
                handle.write(MCAP_FOOTER_WITHOUT_SUMMARY)
            self.writer.counts = dict(sealed.counts)
            self.writer.min_timestamp, self.writer.max_timestamp = sealed.min_timestamp, sealed.max_timestamp
            cast(Any, self.writer).storage = _AlreadyEnded(storage.path)
            self.writer.close()

    def close(self) -> None:
        if self._ended:
            return
        try:
            self.writer.close()
            self._ended = True
        except OSError as exc:
            self._salvage()
            raise MmtrackError(f"{self.path}: cannot write: {exc.strerror}; the {self._sealed.frames} frames "
                               "before are kept in a readable bag") from None

    @property
    def paths(self) -> list[Path]:
        return [self.path]

    def __enter__(self) -> BagPoseSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
