"""A simulated Motive server on loopback, speaking NatNet as Motive 2 (NatNet 3.1) or Motive 3 (NatNet 4.1) does.

It answers a connect with its server description and a model-definition request with its rigid bodies,
then streams frames of data at ``rate`` Hz to the client that connected (unicast), each rigid body's pose
from its trajectory. Faults on request: frames cut short, frames whose bytes are junk, a header whose size
disagrees, a message id nobody uses, a body whose tracking is lost. It is the client's test double: the
bytes follow NatNet's layouts field by field (the SDK's ``NatNetClient.py`` unpacking order, which the
``natnet`` package implements), so a client that reads these reads Motive.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mmtrack.geometry import rotations_from_xyzw
from mmtrack.testbed.natnet import (
    HEADER,
    NAT_CONNECT,
    NAT_FRAMEOFDATA,
    NAT_MODELDEF,
    NAT_REQUEST_MODELDEF,
    NAT_SERVERINFO,
    SERVER_INFO_NAME_BYTES,
)

#: Motive's high-resolution clock: 10 MHz on the machines we know of
CLOCK_FREQUENCY = 10_000_000


@dataclass(frozen=True)
class SimulatedRigidBody:
    """A rigid body Motive tracks: ``pose(t)`` gives (position (3,), quaternion (qx, qy, qz, qw)) at Motive time t."""

    body_id: int
    name: str
    pose: Callable[[float], tuple[np.ndarray, np.ndarray]]
    markers: np.ndarray  # (M, 3) in the body frame, metres
    mean_error: float = 0.0002
    lost: Callable[[float], bool] = lambda t: False


def _at_least(version: tuple[int, ...], *wanted: int) -> bool:
    return tuple(version[: len(wanted)]) >= wanted


def _string(text: str) -> bytes:
    return text.encode("utf-8") + b"\0"


def _dataset(version: tuple[int, ...], count: int, body: bytes) -> bytes:
    """A counted data set; NatNet 4.1 puts its size in bytes after the count."""
    return struct.pack("<I", count) + (struct.pack("<I", len(body)) if _at_least(version, 4, 1) else b"") + body


def server_info_payload(version: tuple[int, int, int, int], application: str = "Motive",
                        server_version: tuple[int, int, int, int] = (3, 0, 1, 0), data_port: int = 1511) -> bytes:
    """sServerDescription: name, versions, then (NatNet 3+) clock rate, data port, multicast flag and group."""
    name = application.encode("utf-8")[: SERVER_INFO_NAME_BYTES - 1].ljust(SERVER_INFO_NAME_BYTES, b"\0")
    payload = name + bytes(server_version) + bytes(version)
    if _at_least(version, 3):
        payload += struct.pack("<QH?4B", CLOCK_FREQUENCY, data_port, False, 239, 255, 42, 99)
    return payload


def model_definitions_payload(version: tuple[int, ...], bodies: list[SimulatedRigidBody]) -> bytes:
    """NAT_MODELDEF: one rigid body description (type 1) per body."""
    datasets = b""
    for body in bodies:
        description = _string(body.name) + struct.pack("<II3f", body.body_id, 0xFFFFFFFF, 0.0, 0.0, 0.0)
        if _at_least(version, 4, 2):
            description += struct.pack("<4f", 0.0, 0.0, 0.0, 1.0)
        if _at_least(version, 3):
            markers = np.asarray(body.markers, dtype=np.float32)
            description += struct.pack("<I", len(markers)) + markers.tobytes()
            description += struct.pack(f"<{len(markers)}I", *([0] * len(markers)))
            if _at_least(version, 4):
                description += b"".join(_string(f"Marker{k + 1}") for k in range(len(markers)))
        datasets += struct.pack("<I", 1)
        datasets += (struct.pack("<I", len(description)) if _at_least(version, 4, 1) else b"") + description
    return struct.pack("<I", len(bodies)) + datasets


def frame_payload(version: tuple[int, ...], frame: int, motive_time: float, bodies: list[SimulatedRigidBody],
                  latency_s: float = 0.004) -> bytes:
    """NAT_FRAMEOFDATA: prefix, marker sets, unlabeled markers, rigid bodies, skeletons, (4.1) assets,
    labeled markers, force plates, devices, suffix."""
    out = struct.pack("<I", frame)
    sets = b""
    labeled = b""
    rigid = b""
    for body in bodies:
        position, quaternion = body.pose(motive_time)
        R = _matrix(quaternion)
        world = (np.asarray(body.markers) @ R.T + position).astype(np.float32)
        sets += _string(body.name) + struct.pack("<I", len(world)) + world.tobytes()
        lost = body.lost(motive_time)
        if lost:  # Motive reports the last pose, flagged not tracked
            position, quaternion = np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])
        rigid += struct.pack("<I3f4f", body.body_id, *position, *quaternion)
        if not _at_least(version, 3):
            rigid += struct.pack("<I", len(world)) + world.tobytes()
            if _at_least(version, 2):
                rigid += struct.pack(f"<{len(world)}I", *range(1, len(world) + 1))
                rigid += struct.pack(f"<{len(world)}f", *([0.014] * len(world)))
        if _at_least(version, 2):
            rigid += struct.pack("<f", 0.0 if lost else body.mean_error)
        if _at_least(version, 2, 6):
            rigid += struct.pack("<H", 0 if lost else 1)
        for k, point in enumerate(world):
            labeled += struct.pack("<I3ff", (body.body_id << 16) | (k + 1), *point, 0.014)
            if _at_least(version, 2, 6):
                labeled += struct.pack("<H", 0x04 | 0x08)  # model solved, has model
            if _at_least(version, 3):
                labeled += struct.pack("<f", 0.0001)
    out += _dataset(version, len(bodies), sets)
    out += _dataset(version, 0, b"")  # unlabeled markers
    out += _dataset(version, len(bodies), rigid)
    if _at_least(version, 2, 1):
        out += _dataset(version, 0, b"")  # skeletons
    if _at_least(version, 4, 1):
        out += _dataset(version, 0, b"")  # assets
    if _at_least(version, 2, 3):
        out += _dataset(version, sum(len(b.markers) for b in bodies), labeled)
    if _at_least(version, 2, 9):
        out += _dataset(version, 0, b"")  # force plates
    if _at_least(version, 2, 11):
        out += _dataset(version, 0, b"")  # devices
    out += struct.pack("<II", 0, 0)  # timecode, subframe
    out += struct.pack("<d", motive_time) if _at_least(version, 2, 7) else struct.pack("<f", motive_time)
    if _at_least(version, 3):
        exposure = int(round(motive_time * CLOCK_FREQUENCY))
        received = exposure + int(0.6 * latency_s * CLOCK_FREQUENCY)
        out += struct.pack("<QQQ", exposure, received, exposure + int(round(latency_s * CLOCK_FREQUENCY)))
    out += struct.pack("<H", 0)  # frame parameters
    return out


def _matrix(quaternion: np.ndarray) -> np.ndarray:
    return rotations_from_xyzw(quaternion)


def packet(message: int, payload: bytes) -> bytes:
    return HEADER.pack(message, len(payload)) + payload


class SimulatedMotive:
    """The server: ``start()``, connect a client to ``port``, then ``stream(seconds)``.

    ``faults`` maps a frame number to what happens to it: ``"truncate"`` (cut mid-rigid-bodies),
    ``"junk"`` (random bytes under a valid header), ``"bad size"`` (header says more than is sent),
    ``"unknown"`` (an unused message id), ``"drop"`` (not sent).
    """

    def __init__(self, bodies: list[SimulatedRigidBody], version: tuple[int, int, int, int] = (4, 1, 0, 0),
                 rate: float = 120.0, faults: dict[int, str] | None = None, seed: int = 0) -> None:
        self.bodies, self.version, self.rate = bodies, version, float(rate)
        self.faults = dict(faults or {})
        self.rng = np.random.default_rng(seed)
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        self.socket.bind(("127.0.0.1", 0))
        self.port = self.socket.getsockname()[1]
        self.client: tuple[str, int] | None = None
        self.connected = threading.Event()
        self.sent: deque[tuple[int, float]] = deque(maxlen=100_000)  # (frame, Motive time) of frames sent whole
        self.frames_sent = 0
        self.latency_s = 0.004  # exposure to transmit, as its stamps say; each frame is sent that late
        self.stream_start = time.monotonic()  # the monotonic time of Motive time 0 (fixed when streaming starts)
        self._epoch: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._answer, name="simulated-motive", daemon=True)

    def start(self) -> SimulatedMotive:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self.socket.close()
        self._thread.join(timeout=2.0)

    def __enter__(self) -> SimulatedMotive:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _answer(self) -> None:
        self.socket.settimeout(0.05)
        while not self._stop.is_set():
            try:
                data, sender = self.socket.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if len(data) < HEADER.size:
                continue
            message = HEADER.unpack_from(data)[0]
            if message == NAT_CONNECT:
                self.client = sender
                self.socket.sendto(packet(NAT_SERVERINFO, server_info_payload(self.version)), sender)
                self.connected.set()
            elif message == NAT_REQUEST_MODELDEF:
                self.socket.sendto(packet(NAT_MODELDEF, model_definitions_payload(self.version, self.bodies)),
                                   sender)

    def stream(self, seconds: float, start_frame: int = 0, real_time: bool = True) -> None:
        """Send ``seconds`` of frames to the connected client (at ``rate``, paced when ``real_time``)."""
        if not self.connected.wait(timeout=5.0) or self.client is None:
            raise RuntimeError("no client connected")
        if self._epoch is None:
            # Motive's clock: fixed once, so a stream called in pieces, or sent late, keeps one time base
            self._epoch = time.monotonic() - start_frame / self.rate
            self.stream_start = self._epoch
        for k in range(int(round(seconds * self.rate))):
            frame = start_frame + k
            motive_time = frame / self.rate
            if self._stop.is_set():
                return
            if real_time:
                delay = self._epoch + motive_time + self.latency_s - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            self.frames_sent = frame + 1
            payload = frame_payload(self.version, frame, motive_time, self.bodies, self.latency_s)
            fault = self.faults.get(frame)
            if fault == "drop":
                continue
            if fault == "truncate":
                data = packet(NAT_FRAMEOFDATA, payload)[: 4 + len(payload) // 2]
            elif fault == "junk":
                data = packet(NAT_FRAMEOFDATA, self.rng.integers(0, 256, len(payload) // 3, np.uint8).tobytes())
            elif fault == "bad size":
                data = HEADER.pack(NAT_FRAMEOFDATA, len(payload) + 40) + payload
            elif fault == "unknown":
                data = packet(99, payload)
            else:
                data = packet(NAT_FRAMEOFDATA, payload)
                self.sent.append((frame, motive_time))
            self.socket.sendto(data, self.client)
