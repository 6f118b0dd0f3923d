"""The testbed's Dynamixel AX-12A servo, which turns the camera assembly.

Protocol 1.0 through ROBOTIS's ``dynamixel_sdk``. Units of the AX-12A's control
table: a position is 0..1023 over 300 degrees (512 is the middle, our 0 rad);
a joint-mode moving speed is 0.111 rpm per unit (0 means "as fast as it can").
"""

from __future__ import annotations

import math
import time

from mmtrack.errors import MmtrackError, need

#: AX-12A control table (address, size in bytes)
MODEL_NUMBER = (0, 2)
TORQUE_ENABLE = (24, 1)
GOAL_POSITION = (30, 2)
MOVING_SPEED = (32, 2)
PRESENT_POSITION = (36, 2)
MOVING = (46, 1)

AX12_MODEL = 12
RADIANS_PER_UNIT = math.radians(300.0) / 1023.0
CENTRE_UNITS = 512
RAD_PER_S_PER_SPEED_UNIT = 0.111 * 2.0 * math.pi / 60.0
MAX_SPEED_UNITS = 1023


class ServoError(MmtrackError):
    """The servo did not answer, answered garbage, or reported an error."""


def angle_to_units(angle: float) -> int:
    units = round(CENTRE_UNITS + angle / RADIANS_PER_UNIT)
    if not 0 <= units <= 1023:
        raise ServoError(f"angle {math.degrees(angle):.1f} deg is outside the AX-12A's +-150 deg")
    return int(units)


def units_to_angle(units: int) -> float:
    return (units - CENTRE_UNITS) * RADIANS_PER_UNIT


def speed_to_units(speed: float) -> int:
    units = round(abs(speed) / RAD_PER_S_PER_SPEED_UNIT)
    if not 1 <= units <= MAX_SPEED_UNITS:
        raise ServoError(f"speed {speed:.3f} rad/s is outside the AX-12A's 0.012..11.9 rad/s")
    return int(units)


class AX12Servo:
    """One AX-12A on a serial port (a USB2Dynamixel/U2D2, or anything that speaks its bytes).

    Use as a context manager; every call raises :class:`ServoError` with the
    SDK's own words when the exchange fails.
    """

    def __init__(self, port: str, servo_id: int = 1, baudrate: int = 1_000_000, reply_margin_ms: float = 0.0) -> None:
        """``reply_margin_ms`` is added to the SDK's wait for a status packet (its transfer time plus twice a
        16 ms USB latency timer): for an adapter with a longer timer, or a host too busy to answer at once."""
        need("dynamixel_sdk", "testbed", "the AX-12A servo")
        from dynamixel_sdk import PacketHandler, PortHandler

        class _PortHandler(PortHandler):
            def setPacketTimeout(self, packet_length):  # noqa: N802 - the SDK's name
                super().setPacketTimeout(packet_length)
                self.packet_timeout += reply_margin_ms

        self.port_name = port
        self.servo_id = int(servo_id)
        self.baudrate = int(baudrate)
        self.port = _PortHandler(port)
        self.packets = PacketHandler(1.0)
        self.retries = 0

    # -- connection -------------------------------------------------------------
    def open(self) -> int:
        """Open the port and ping the servo; returns its model number (12 for an AX-12A)."""
        try:
            opened = self.port.openPort() and self.port.setBaudRate(self.baudrate)
        except OSError as exc:  # pyserial's SerialException is an OSError
            raise ServoError(f"{self.port_name}: cannot open ({exc})") from None
        if not opened:
            raise ServoError(f"{self.port_name}: cannot open at {self.baudrate} baud")
        model, result, error = self.packets.ping(self.port, self.servo_id)
        self._check(result, error, "ping")
        if model != AX12_MODEL:
            raise ServoError(f"{self.port_name}: servo {self.servo_id} is model {model}, not an AX-12A ({AX12_MODEL})")
        return int(model)

    def close(self) -> None:
        if self.port.is_open:
            self.port.closePort()

    def __enter__(self) -> AX12Servo:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- registers ----------------------------------------------------------------
    def _check(self, result: int, error: int, what: str) -> None:
        from dynamixel_sdk import COMM_SUCCESS

        if result != COMM_SUCCESS:
            raise ServoError(f"{self.port_name}: servo {self.servo_id} {what}: {self.packets.getTxRxResult(result)}")
        if error:
            raise ServoError(f"{self.port_name}: servo {self.servo_id} {what}: {self.packets.getRxPacketError(error)}")

    #: exchanges tried before a lost or corrupted status packet is an error. The half-duplex TTL bus loses
    #: the odd packet to noise, and every register we write is idempotent (a goal, a speed, a torque flag),
    #: so trying again is safe; the count of retries is kept in :attr:`retries`.
    ATTEMPTS = 3

    def _exchange(self, call, what: str):
        from dynamixel_sdk import COMM_RX_CORRUPT, COMM_RX_TIMEOUT

        for attempt in range(self.ATTEMPTS):
            *value, result, error = call()
            if result not in (COMM_RX_TIMEOUT, COMM_RX_CORRUPT) or attempt == self.ATTEMPTS - 1:
                break
            self.retries += 1
            self.port.clearPort()
        self._check(result, error, what)
        return value[0] if value else None

    def write(self, register: tuple[int, int], value: int) -> None:
        address, size = register
        write = self.packets.write1ByteTxRx if size == 1 else self.packets.write2ByteTxRx
        self._exchange(lambda: write(self.port, self.servo_id, address, int(value)), f"write {address}")

    def read(self, register: tuple[int, int]) -> int:
        address, size = register
        read = self.packets.read1ByteTxRx if size == 1 else self.packets.read2ByteTxRx
        return int(self._exchange(lambda: read(self.port, self.servo_id, address), f"read {address}"))

    # -- motion -------------------------------------------------------------------
    def enable(self, on: bool = True) -> None:
        self.write(TORQUE_ENABLE, 1 if on else 0)

    def move_to(self, angle: float, speed: float) -> None:
        """Turn to ``angle`` (rad, 0 = centre) at ``speed`` (rad/s)."""
        goal, rate = angle_to_units(angle), speed_to_units(speed)
        self.write(MOVING_SPEED, rate)
        self.write(GOAL_POSITION, goal)

    def angle(self) -> float:
        return units_to_angle(self.read(PRESENT_POSITION))

    def is_moving(self) -> bool:
        return bool(self.read(MOVING))

    def wait(self, timeout: float, poll: float = 0.01) -> float:
        """Wait until the servo stops; returns its angle. ``timeout`` in seconds."""
        deadline = time.monotonic() + timeout
        while self.is_moving():
            if time.monotonic() > deadline:
                raise ServoError(f"{self.port_name}: servo {self.servo_id} still moving after {timeout:.1f} s")
            time.sleep(poll)
        return self.angle()

    def sweep(self, start: float, end: float, speed: float, timeout_margin: float = 2.0) -> list[tuple[float, float]]:
        """The paper's angular trial: go to ``start``, then to ``end`` at ``speed``.

        Returns (time, angle) samples read while sweeping, the servo's own record.
        """
        self.move_to(start, min(abs(speed) * 4, 5.0))
        self.wait(abs(start) * 2 / max(abs(speed), 1e-3) + timeout_margin)
        self.move_to(end, speed)
        samples = []
        begin = time.monotonic()
        deadline = begin + abs(end - start) / abs(speed) + timeout_margin
        while True:
            samples.append((time.monotonic() - begin, self.angle()))
            if not self.is_moving():
                samples.append((time.monotonic() - begin, self.angle()))  # where it came to rest
                return samples
            if time.monotonic() > deadline:
                raise ServoError(f"{self.port_name}: sweep did not finish in time")
