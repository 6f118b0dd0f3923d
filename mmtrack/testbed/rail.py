"""The linear rail: a GRBL-style G-code stepper controller over serial, behind a small interface.

The paper's cameras ride a belt-driven rail. :class:`LinearRail` is what the
trial runner needs of any rail; :class:`GrblRail` implements it for GRBL 1.1
(the usual firmware of hobby CNC boards) on one axis, X, in millimetres:

- ``home()`` sends ``$H`` and waits for its ``ok`` (GRBL replies once homed);
- ``move_to(m, speed)`` checks the target against the soft limits first, then
  sends ``G90 G21`` once and ``G1 X<mm> F<mm/min>``;
- ``status()`` sends the real-time ``?`` and parses ``<State|MPos:x,y,z|...>``;
- ``wait()`` polls the status until the state is ``Idle``, and returns the
  (time, position) samples it saw, the rail's own record of the motion;
- ``unlock()`` (``$X``) and ``reset()`` (Ctrl-X) clear an alarm.

Every reply is checked: ``error:N`` and ``ALARM:N`` raise :class:`RailError`
with GRBL's meaning, and a reply that does not come within ``timeout`` raises
too (the line may have been lost; the caller decides whether to resend), so a
trial never hangs on a silent controller.
"""

from __future__ import annotations

import re
import time
from collections import deque
from dataclasses import dataclass
from typing import Protocol

from mmtrack.errors import MmtrackError, need

#: GRBL 1.1's error and alarm codes that a rail meets
GRBL_ERRORS = {1: "G-code words consist of a letter and a value", 2: "numeric value format is not valid",
               9: "G-code locked out during alarm or jog state (home or unlock first)",
               15: "jog target exceeds machine travel", 20: "unsupported or invalid g-code command"}
GRBL_ALARMS = {1: "hard limit triggered (position lost: home again)",
               2: "soft limit: the target is outside the machine travel", 3: "reset while in motion",
               8: "homing fail: pull-off did not clear the limit switch",
               9: "homing fail: could not find the limit switch"}
_STATUS = re.compile(r"<(?P<state>[A-Za-z]+)(?::\d)?\|MPos:(?P<x>-?[\d.]+),(?P<y>-?[\d.]+),(?P<z>-?[\d.]+)")


class RailError(MmtrackError):
    """The rail controller refused a command, raised an alarm, or did not answer."""


@dataclass(frozen=True)
class RailStatus:
    state: str  # GRBL's: Idle, Run, Home, Alarm, Hold, ...
    position: float  # metres along the rail
    t: float  # monotonic seconds when the report arrived


class LinearRail(Protocol):
    """What the trial runner needs of a rail; positions in metres, speeds in metres per second."""

    def home(self) -> None: ...

    def move_to(self, position: float, speed: float) -> None: ...

    def status(self) -> RailStatus: ...

    def wait(self, timeout: float) -> list[RailStatus]: ...

    def close(self) -> None: ...


class GrblRail:
    """A GRBL 1.1 controller driving the rail's carriage along X."""

    def __init__(self, port: str, travel: tuple[float, float] = (0.0, 1.5), baudrate: int = 115200,
                 timeout: float = 2.0, serial_factory=None) -> None:
        need("serial", "testbed", "the GRBL rail")
        import serial

        self.port_name = port
        self.travel = travel
        self.timeout = timeout
        factory = serial_factory or serial.Serial
        try:
            self.serial = factory(port, baudrate=baudrate, timeout=0.05)
        except (OSError, serial.SerialException) as exc:
            raise RailError(f"{port}: cannot open the rail controller: {exc}") from None
        self._pending = ""
        self._lines: deque[str] = deque()
        self._modal_set = False
        # an Arduino board resets when the port opens and greets after booting; others do not reset, and a
        # soft reset makes them greet (the serial driver may have flushed a greeting sent before we opened)
        try:
            self.banner = self._read_until(lambda line: line.startswith("Grbl"), 0.3, "the GRBL banner")
        except RailError:
            self.serial.write(b"\x18")
            self.banner = self._read_until(lambda line: line.startswith("Grbl"), 3.0, "the GRBL banner")

    def close(self) -> None:
        self.serial.close()

    def __enter__(self) -> GrblRail:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the wire -------------------------------------------------------------------
    def _next_line(self) -> str | None:
        """The next complete line the controller sent, or None after a short wait for one.

        Lines are kept in arrival order: a reply and an alarm often come in one read, and the alarm must
        reach whoever reads next."""
        if not self._lines:
            data = self.serial.read(self.serial.in_waiting or 1)
            if data:
                self._pending += data.decode(errors="replace")
                *complete, self._pending = re.split(r"\r?\n", self._pending)
                self._lines.extend(line.strip() for line in complete if line.strip())
        return self._lines.popleft() if self._lines else None

    def _read_until(self, done, timeout: float, what: str) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            line = self._next_line()
            if line is not None:
                if line.startswith("ALARM:"):
                    code = int(line.split(":")[1])
                    raise RailError(f"{self.port_name}: alarm {code}: {GRBL_ALARMS.get(code, 'see GRBL docs')}")
                if done(line):
                    return line
        raise RailError(f"{self.port_name}: no reply ({what}) within {timeout:g} s")

    def command(self, line: str, timeout: float | None = None) -> None:
        """Send one line and wait for its ``ok``; ``error:N`` and ``ALARM:N`` raise."""
        self.serial.write(f"{line}\n".encode())
        reply = self._read_until(lambda text: text == "ok" or text.startswith("error:"),
                                 self.timeout if timeout is None else timeout, f"to {line!r}")
        if reply.startswith("error:"):
            code = int(reply.split(":")[1])
            meaning = GRBL_ERRORS.get(code, "see GRBL docs")
            raise RailError(f"{self.port_name}: {line!r} refused: error {code}: {meaning}")

    # -- the interface ----------------------------------------------------------------
    def home(self, timeout: float = 60.0) -> None:
        self.command("$H", timeout=timeout)

    def unlock(self) -> None:
        self.command("$X")

    def reset(self) -> None:
        """Soft reset (Ctrl-X): stops at once, GRBL restarts (and comes back locked if homing is enabled)."""
        self.serial.write(b"\x18")
        self._read_until(lambda line: line.startswith("Grbl"), 2.0, "the banner after a reset")
        self._modal_set = False

    def move_to(self, position: float, speed: float) -> None:
        low, high = self.travel
        if not low <= position <= high:
            raise RailError(f"{self.port_name}: target {position:.3f} m is outside the rail's travel "
                            f"{low:g}-{high:g} m")
        if not speed > 0:
            raise RailError(f"{self.port_name}: speed must be positive, got {speed}")
        if not self._modal_set:
            self.command("G90 G21")  # absolute positions, millimetres
            self._modal_set = True
        self.command(f"G1 X{1e3 * position:.3f} F{60e3 * speed:.1f}")

    def status(self) -> RailStatus:
        self.serial.write(b"?")
        line = self._read_until(lambda text: text.startswith("<"), self.timeout, "to a status query")
        match = _STATUS.match(line)
        if match is None:
            raise RailError(f"{self.port_name}: unreadable status report {line!r}")
        return RailStatus(match["state"], float(match["x"]) * 1e-3, time.monotonic())

    def wait(self, timeout: float, poll: float = 0.02) -> list[RailStatus]:
        """Poll until the carriage is idle; the samples are the rail's record of the motion."""
        deadline = time.monotonic() + timeout
        samples = []
        while time.monotonic() < deadline:
            status = self.status()
            samples.append(status)
            if status.state == "Alarm":
                raise RailError(f"{self.port_name}: the controller is in alarm at {status.position:.3f} m")
            if status.state == "Idle":
                return samples
            time.sleep(poll)
        raise RailError(f"{self.port_name}: still moving after {timeout:g} s")
