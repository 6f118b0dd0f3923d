"""A simulated AX-12A behind a pseudo-terminal: Dynamixel Protocol 1.0, byte for byte.

For testing the servo driver without the servo. A packet is::

    0xFF 0xFF ID LENGTH INSTRUCTION PARAMETERS... CHECKSUM
    CHECKSUM = ~(ID + LENGTH + INSTRUCTION + sum(PARAMETERS)) & 0xFF

and the servo answers with a status packet ``0xFF 0xFF ID LENGTH ERROR
PARAMETERS... CHECKSUM``. PING, READ and WRITE are served from a 50-byte control
table; a bad checksum is answered with the checksum error bit, as the real
servo does. The horn moves towards the goal at the commanded speed in real
time, so drivers see motion and the MOVING flag.
"""

from __future__ import annotations

import time

from mmtrack.testbed.pseudo_terminal import PseudoTerminalDevice

INSTRUCTION_PING, INSTRUCTION_READ, INSTRUCTION_WRITE = 0x01, 0x02, 0x03
ERROR_CHECKSUM, ERROR_INSTRUCTION, ERROR_RANGE = 0x10, 0x40, 0x08
UNITS_PER_S_PER_SPEED_UNIT = 0.111 * 6.0 / (300.0 / 1023.0)  # rpm -> deg/s -> position units/s
FULL_SPEED_UNITS = 1023  # speed 0 in joint mode: as fast as the motor goes (~114 rpm)


def checksum(body: bytes) -> int:
    return (~sum(body)) & 0xFF


class SimulatedAX12(PseudoTerminalDevice):
    """An AX-12A on the slave end of a pty; :attr:`port` is the path to open."""

    def __init__(self, servo_id: int = 1, position: int = 512) -> None:
        self.table = bytearray(50)
        self.table[0:2] = (12).to_bytes(2, "little")  # model number
        self.table[2] = 24  # firmware
        self.table[3] = servo_id
        self.table[4] = 1  # 1 Mbaud
        self.table[36:38] = position.to_bytes(2, "little")
        self.table[30:32] = position.to_bytes(2, "little")
        self._position = float(position)
        self.corrupt_replies = 0  # this many replies from now on have a wrong checksum
        self.packets_seen = 0
        self._buffer = bytearray()
        super().__init__()
        self.start()

    # -- physics -------------------------------------------------------------------
    def _tick(self) -> None:
        now = time.monotonic()
        dt, self._last = now - self._last, now
        goal = int.from_bytes(self.table[30:32], "little")
        speed_units = int.from_bytes(self.table[32:34], "little") or FULL_SPEED_UNITS
        step = speed_units * UNITS_PER_S_PER_SPEED_UNIT * dt
        if self.table[24]:  # torque on: the horn follows the goal
            delta = goal - self._position
            self._position = goal if abs(delta) <= step else self._position + step * (1 if delta > 0 else -1)
        self.table[36:38] = int(round(self._position)).to_bytes(2, "little")
        self.table[46] = 1 if abs(goal - self._position) >= 1 and self.table[24] else 0

    # -- protocol ------------------------------------------------------------------
    def _receive(self, data: bytes) -> None:
        self._buffer += data
        while True:
            packet = self._take_packet(self._buffer)
            if packet is None:
                break
            with self._lock:
                reply = self._answer(packet)
            if reply is not None:
                self._send(reply)

    @staticmethod
    def _take_packet(buffer: bytearray) -> bytes | None:
        start = buffer.find(b"\xff\xff")
        if start < 0:
            del buffer[:-1]
            return None
        del buffer[:start]
        if len(buffer) < 4:
            return None
        length = buffer[3]
        if len(buffer) < 4 + length:
            return None
        packet = bytes(buffer[: 4 + length])
        del buffer[: 4 + length]
        return packet

    def _status(self, error: int, parameters: bytes = b"") -> bytes:
        body = bytes([self.table[3], len(parameters) + 2, error]) + parameters
        reply = b"\xff\xff" + body + bytes([checksum(body)])
        if self.corrupt_replies > 0:
            self.corrupt_replies -= 1
            reply = reply[:-1] + bytes([reply[-1] ^ 0x5A])
        return reply

    def _answer(self, packet: bytes) -> bytes | None:
        self.packets_seen += 1
        servo_id, length, instruction = packet[2], packet[3], packet[4]
        parameters, received = packet[5 : 3 + length], packet[3 + length]
        if servo_id not in (self.table[3], 0xFE):
            return None  # another servo's packet: stay silent
        if checksum(packet[2 : 3 + length]) != received:
            return self._status(ERROR_CHECKSUM)
        if instruction == INSTRUCTION_PING:
            return self._status(0)
        if instruction == INSTRUCTION_READ and len(parameters) == 2:
            address, count = parameters
            if address + count > len(self.table):
                return self._status(ERROR_RANGE)
            return self._status(0, bytes(self.table[address : address + count]))
        if instruction == INSTRUCTION_WRITE and len(parameters) >= 2:
            address, data = parameters[0], parameters[1:]
            if address + len(data) > len(self.table) or address < 24:  # EEPROM writes are not simulated
                return self._status(ERROR_RANGE)
            self.table[address : address + len(data)] = data
            return self._status(0)
        return self._status(ERROR_INSTRUCTION)
