"""OptiTrack ground truth, live: a NatNet client that records rigid bodies during trials.

Motive streams NatNet over UDP. The client sends commands to the server's command port (1510): a
connect, answered by the server's description (its NatNet protocol version, which fixes the frame
layout, and its high-resolution clock rate); a request for the model definitions (rigid body names
and ids). Frames of data then arrive at 120 Hz: in unicast, on the socket that sent the connect; in
multicast, on the group's data port (1511).

The frame layouts, version by version, are parsed by the ``natnet`` package. The socket loop is ours:
that package's own client thread ends at the first packet it cannot parse (and prints to stdout),
and a trial must record through a bad packet. Every packet that is cut short or does not parse is
dropped and counted; nothing else stops the recording.

Each rigid body of each frame becomes a :class:`RigidBodySample`. Its ``t`` is mid-exposure on this
machine's monotonic clock (the clock of the cameras' stamps): Motive's own mid-exposure stamp, mapped
onto our clock by :class:`ClockMap` (the least delayed recent packet, its transmit stamp against its
arrival), so a packet held up on the way does not move its frame in time. The bare one-way delay stays
in; on a LAN it is well under a millisecond, and ``mmtrack eval --offset auto`` finds what is left.
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from mmtrack.errors import MmtrackError, need

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_FRAMEOFDATA = 7
NAT_KEEPALIVE = 10
COMMAND_PORT = 1510
DATA_PORT = 1511
MULTICAST_GROUP = "239.255.42.99"
#: sServerDescription: szName[256], server version[4], NatNet version[4], then (NatNet 3+) the clock rate
SERVER_INFO_NAME_BYTES = 256
HEADER = struct.Struct("<HH")

#: the recording's columns: the contract's pose columns, then what NatNet adds
NATNET_COLUMNS = ["t", "body", "x", "y", "z", "qx", "qy", "qz", "qw", "valid", "id", "frame", "mean_error_m",
                  "motive_time", "latency_s", "received"]


class NatNetError(MmtrackError):
    """No server answered, or it answered in a way we cannot use."""


@dataclass(frozen=True)
class RigidBodySample:
    """One rigid body in one mocap frame (positions in metres, Motive's frame; quaternion qx, qy, qz, qw)."""

    t: float  # mid-exposure, this machine's monotonic clock (see the module docstring)
    body: str
    body_id: int
    frame: int
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    valid: bool  # Motive's tracking-valid flag (and finite numbers)
    mean_error: float  # mean marker error, metres
    motive_time: float  # Motive's own frame timestamp, seconds
    latency: float | None  # transmit minus mid-exposure, seconds (NatNet 3+)
    received: float  # arrival, monotonic seconds

    def row(self) -> list[object]:
        return [repr(self.t), self.body, *map(repr, self.position), *map(repr, self.quaternion), int(self.valid),
                self.body_id, self.frame, repr(self.mean_error), repr(self.motive_time),
                "" if self.latency is None else repr(self.latency), repr(self.received)]


@dataclass
class NatNetStats:
    """What arrived and what was dropped."""

    packets: int = 0
    frames: int = 0
    truncated: int = 0  # shorter than their header says
    malformed: int = 0  # the layout of their version does not parse
    other: int = 0  # message ids we do not use
    kinds: dict[str, int] = field(default_factory=dict)

    @property
    def dropped(self) -> int:
        return self.truncated + self.malformed

    def summary(self) -> str:
        return (f"{self.frames} mocap frames from {self.packets} packets; dropped {self.truncated} cut short and "
                f"{self.malformed} malformed")


@dataclass(frozen=True)
class ServerDescription:
    application: str
    server_version: tuple[int, ...]
    natnet_version: tuple[int, ...]
    clock_frequency: int | None  # ticks per second of the mid-exposure/transmit stamps (NatNet 3+)


def _parse_server_info(payload: bytes) -> ServerDescription:
    from natnet import Version
    from natnet.packet_buffer import PacketBuffer
    from natnet.server_info import ServerInfo

    info = ServerInfo.read_from_buffer(PacketBuffer(payload), Version(0))
    frequency = None
    rest = SERVER_INFO_NAME_BYTES + 8
    if len(payload) >= rest + 8:
        frequency = struct.unpack_from("<Q", payload, rest)[0] or None
    return ServerDescription(info.application_name, tuple(info.server_version.components),
                             tuple(info.nat_net_protocol_version.components), frequency)


class ClockMap:
    """Motive's clock onto this machine's: ``ours = motive + offset``, with the offset the smallest
    ``arrival - transmit`` of the last ``window_s`` seconds.

    A packet can only be delayed (a busy network, a busy receiving thread), never early, so the least
    delayed of the recent ones is the closest to the true clock offset plus the bare one-way delay; a
    window of seconds follows the clocks' drift (parts per million). Each frame's own arrival time would
    carry its own delay into the ground truth's stamps instead.
    """

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self._candidates: deque[tuple[float, float]] = deque()  # (arrival, delay), delays increasing

    def offset(self, arrival: float, delay: float) -> float:
        while self._candidates and self._candidates[-1][1] >= delay:
            self._candidates.pop()
        self._candidates.append((arrival, delay))
        while self._candidates[0][0] < arrival - self.window_s:
            self._candidates.popleft()
        return self._candidates[0][1]


class NatNetClient:
    """Receives rigid bodies from a Motive (NatNet) server; ``on_frame`` is called for every frame that parses.

    ``server``/``command_port``: where Motive listens for commands. ``multicast``: Motive's multicast group
    (its default streaming) joined on ``data_port``; ``None`` for unicast.
    """

    def __init__(self, server: str = "127.0.0.1", command_port: int = COMMAND_PORT, multicast: str | None = None,
                 data_port: int = DATA_PORT, local: str = "0.0.0.0", timeout_s: float = 2.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        need("natnet", "testbed", "the NatNet client")
        self.server, self.command_port = server, int(command_port)
        self.multicast, self.data_port, self.local = multicast, int(data_port), local
        self.timeout_s = float(timeout_s)
        self.clock = clock
        self.stats = NatNetStats()
        self.description: ServerDescription | None = None
        self.names: dict[int, str] = {}
        self._version = None
        self._sockets: list[socket.socket] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._listeners: list[Callable[[list[RigidBodySample]], None]] = []
        self._clock = ClockMap()

    @property
    def address(self) -> str:
        return f"{self.server}:{self.command_port}"

    def on_frame(self, listener: Callable[[list[RigidBodySample]], None]) -> None:
        self._listeners = [*self._listeners, listener]  # a new list: the receiving thread iterates the old one

    def remove_listener(self, listener: Callable[[list[RigidBodySample]], None]) -> None:
        self._listeners = [other for other in self._listeners if other != listener]

    def connect(self) -> ServerDescription:
        """Ask the server who it is and what it tracks; raises :class:`NatNetError` if it does not answer."""
        from natnet import Version

        try:
            command = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            command.bind((self.local, 0))
            self._sockets.append(command)
            if self.multicast:
                data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
                data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                data.bind(("", self.data_port))
                membership = socket.inet_aton(self.multicast) + socket.inet_aton(self.local)
                data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
                self._sockets.append(data)
        except OSError as exc:
            self.close()
            raise NatNetError(f"NatNet {self.address}: cannot open a socket: {exc.strerror}") from None
        self._send(NAT_CONNECT, b"Ping\0")
        payload = self._await(NAT_SERVERINFO)
        if payload is None:
            self.close()
            raise NatNetError(f"NatNet {self.address}: no server answered within {self.timeout_s:g} s (is Motive "
                              "streaming, and is this machine's address its streaming interface?)")
        try:
            self.description = _parse_server_info(payload)
        except (struct.error, UnicodeDecodeError, ValueError):
            self.close()
            raise NatNetError(f"NatNet {self.address}: the server's description does not parse") from None
        self._version = Version(*self.description.natnet_version)
        self._send(NAT_REQUEST_MODELDEF, b"\0")
        definitions = self._await(NAT_MODELDEF)
        if definitions is not None:
            self._read_names(definitions)
        return self.description

    def start(self) -> None:
        """Receive in a thread of its own until :meth:`close`."""
        if self.description is None:
            self.connect()
        self._thread = threading.Thread(target=self._receive_loop, name="natnet", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for sock in self._sockets:
            sock.close()
        self._sockets = []

    def __enter__(self) -> NatNetClient:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- receiving -------------------------------------------------------------------------------------
    def _send(self, message: int, payload: bytes) -> None:
        try:
            self._sockets[0].sendto(HEADER.pack(message, len(payload)) + payload, (self.server, self.command_port))
        except OSError as exc:
            raise NatNetError(f"NatNet {self.address}: cannot send: {exc.strerror}") from None

    def _await(self, wanted: int) -> bytes | None:
        """The payload of the first ``wanted`` message within the timeout; frames before it are skipped (they
        cannot be parsed before the server's description fixes the protocol version)."""
        deadline = self.clock() + self.timeout_s
        command = self._sockets[0]
        while (left := deadline - self.clock()) > 0:
            command.settimeout(left)
            try:
                packet = command.recv(65536)
            except (TimeoutError, BlockingIOError):
                return None
            message = self._split(packet)
            if message is not None and message[0] == wanted:
                return message[1]
        return None

    def _split(self, packet: bytes) -> tuple[int, bytes] | None:
        """(message id, payload), or None for a packet cut short (counted)."""
        self.stats.packets += 1
        if len(packet) < HEADER.size:
            self.stats.truncated += 1
            return None
        message, size = HEADER.unpack_from(packet)
        payload = packet[HEADER.size:]
        if len(payload) < size:
            self.stats.truncated += 1
            return None
        return message, payload[:size] if size else payload

    def _receive_loop(self) -> None:
        import select

        last_keepalive = 0.0
        while not self._stop.is_set():
            if not self.multicast and self.clock() - last_keepalive > 1.0:
                # unicast: Motive forgets a client it has not heard from
                with contextlib.suppress(OSError, NatNetError):
                    self._send(NAT_KEEPALIVE, b"\0")
                last_keepalive = self.clock()
            try:
                ready, _, _ = select.select(self._sockets, [], [], 0.1)
            except (OSError, ValueError):
                return  # closed under us
            for sock in ready:
                try:
                    packet = sock.recv(65536)
                except OSError:
                    continue
                received = self.clock()
                message = self._split(packet)
                if message is None:
                    continue
                if message[0] != NAT_FRAMEOFDATA:
                    self.stats.other += 1
                    continue
                samples = self._parse_frame(message[1], received)
                if samples is None:
                    continue
                self.stats.frames += 1
                for listener in self._listeners:
                    listener(samples)

    def _parse_frame(self, payload: bytes, received: float) -> list[RigidBodySample] | None:
        from natnet import DataFrame
        from natnet.packet_buffer import PacketBuffer

        try:
            frame = DataFrame.read_from_buffer(PacketBuffer(payload), self._version)
        except Exception:  # noqa: BLE001 - a packet that does not parse, whatever the parser raises: dropped
            self.stats.malformed += 1
            return None
        if self.names and any(body.id_num not in self.names for body in frame.rigid_bodies):
            # NatNet has no checksum: junk that happens to parse shows itself by bodies the server never defined
            self.stats.malformed += 1
            return None
        suffix = frame.suffix
        latency = None
        frequency = self.description.clock_frequency if self.description else None
        if frequency and suffix.stamp_transmit is not None and suffix.stamp_camera_mid_exposure is not None:
            ticks = suffix.stamp_transmit - suffix.stamp_camera_mid_exposure
            if 0 <= ticks < frequency:  # under a second; else the stamps are not what they claim
                latency = ticks / frequency
        if frequency and suffix.stamp_camera_mid_exposure is not None:
            exposure = suffix.stamp_camera_mid_exposure / frequency  # Motive's clock, seconds
        else:
            exposure = float(suffix.timestamp)
        transmit = exposure + (latency or 0.0)
        mid_exposure = exposure + self._clock.offset(received, received - transmit)
        samples = []
        for body in frame.rigid_bodies:
            x, y, z = (float(v) for v in body.pos)
            position = (x, y, z)
            qx, qy, qz, qw = (float(v) for v in body.rot)
            quaternion = (qx, qy, qz, qw)
            finite = all(math.isfinite(v) for v in (*position, *quaternion))
            valid = bool(body.tracking_valid if body.tracking_valid is not None else True) and finite
            samples.append(RigidBodySample(
                mid_exposure, self.names.get(body.id_num, f"rigid_body_{body.id_num}"), int(body.id_num),
                int(frame.prefix.frame_number), position, quaternion, valid,
                float(body.marker_error) if body.marker_error is not None else math.nan,
                float(suffix.timestamp), latency, received))
        return samples

    def _read_names(self, payload: bytes) -> None:
        from natnet import DataDescriptions
        from natnet.packet_buffer import PacketBuffer

        try:
            descriptions = DataDescriptions.read_from_buffer(PacketBuffer(payload), self._version)
        except Exception:  # noqa: BLE001 - without names, bodies are recorded by id
            self.stats.malformed += 1
            return
        self.names = {d.id_num: d.name or f"rigid_body_{d.id_num}" for d in descriptions.rigid_bodies}


class NatNetRecorder:
    """Writes every frame's rigid bodies to a CSV as they arrive, a whole frame at a time, flushed.

    The columns start with the pose CSV's (``t,body,x,y,z,qx,qy,qz,qw,valid``), so ``mmtrack eval
    --truth`` reads the file as it is; the rest are NatNet's (:data:`NATNET_COLUMNS`).
    """

    def __init__(self, path: str | Path) -> None:
        from mmtrack.io.files import WholeFrameFiles, csv_text

        self.path = Path(path)
        self._files = WholeFrameFiles(self.path, {"": self.path})
        self._csv_text = csv_text
        self._files.put({"": csv_text([NATNET_COLUMNS])}, frame=False)
        self._lock = threading.Lock()
        self.error: MmtrackError | None = None
        self.frames = 0

    def write(self, samples: list[RigidBodySample]) -> None:
        with self._lock:
            if self.error is not None:
                return
            try:
                self._files.put({"": self._csv_text(s.row() for s in samples)})
                self.frames += 1
            except MmtrackError as exc:  # a full disk: the file keeps its whole frames; the run reports it
                self.error = exc

    def close(self) -> None:
        with self._lock:
            self._files.close()
