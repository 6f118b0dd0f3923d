"""A simulated GRBL 1.1 stepper controller behind a pseudo-terminal, answering as GRBL does.

For testing the rail driver without the rail. What it serves, as GRBL 1.1 on
one axis (X, millimetres):

- a banner ``Grbl 1.1h ['$' for help]`` at start and after a soft reset (Ctrl-X, 0x18);
- line commands, each answered ``ok`` or ``error:N``: ``$H`` (homing: the axis
  runs to 0 and the reply comes when it is there), ``$X`` (unlock after an
  alarm), ``G90``/``G91``/``G21`` (modal, absolute millimetres only are
  honoured), ``G0``/``G1 X.. F..`` (a move at the feed rate, mm/min; the reply
  comes when it is queued, the motion runs on in real time), ``G4 P..``;
- the real-time ``?`` (no newline) answered with a status report
  ``<Idle|MPos:x,0.000,0.000|FS:f,0>`` (``Run``, ``Home``, ``Alarm`` likewise);
- soft limits: a target outside ``[0, max_travel]`` raises ``ALARM:2`` and the
  controller refuses motion (``error:9``) until ``$X``; before homing, motion is
  refused with ``error:9`` too (GRBL's homing lock, ``$22=1``).

Faults for tests: ``drop_next_reply`` (a line's ``ok`` is lost on the wire) and
:meth:`trigger_alarm` (a limit switch hit: ``ALARM:1``).
"""

from __future__ import annotations

import re
import time

from mmtrack.testbed.pseudo_terminal import PseudoTerminalDevice

BANNER = "\r\nGrbl 1.1h ['$' for help]\r\n"
ERROR_UNSUPPORTED, ERROR_LOCKED = 20, 9  # GRBL's "unsupported command", "G-code locked out during alarm"
ALARM_HARD_LIMIT, ALARM_SOFT_LIMIT = 1, 2


class SimulatedGrbl(PseudoTerminalDevice):
    """A GRBL controller on the slave end of a pty; :attr:`port` is the path to open."""

    def __init__(self, max_travel_mm: float = 1500.0, homing_rate_mm_min: float = 3000.0) -> None:
        self.max_travel = max_travel_mm
        self.homing_rate = homing_rate_mm_min
        self.position = max_travel_mm / 3  # unknown until homed
        self.target = self.position
        self.feed = 0.0
        self.state = "Alarm"  # GRBL with homing enabled starts locked, in alarm
        self.homed = False
        self.drop_next_reply = False
        self.lines_seen: list[str] = []
        self._buffer = b""
        super().__init__()
        self.start()
        self._send_text(BANNER)

    # -- the outside world --------------------------------------------------------
    def trigger_alarm(self, code: int = ALARM_HARD_LIMIT) -> None:
        """A limit switch is hit: motion stops, the controller locks."""
        with self._lock:
            self._tick()
            self.target = self.position
            self.state = "Alarm"
            self._send_text(f"ALARM:{code}\r\n")

    # -- the controller -----------------------------------------------------------
    def _send_text(self, text: str) -> None:
        """GRBL speaks text."""
        self._send(text.encode())

    def _tick(self) -> None:
        now = time.monotonic()
        dt, self._last = now - self._last, now
        if self.state in ("Run", "Home"):
            step = self.feed / 60.0 * dt
            gap = self.target - self.position
            if abs(gap) <= step:
                self.position = self.target
                self.state = "Idle"
            else:
                self.position += step if gap > 0 else -step

    def _receive(self, data: bytes) -> None:
        for byte in data:
            if byte == ord("?"):  # real-time: answered at once, never queued as a line
                with self._lock:
                    self._tick()
                    self._send_text(f"<{self.state}|MPos:{self.position:.3f},0.000,0.000|FS:{self.feed:.0f},0>\r\n")
            elif byte == 0x18:
                with self._lock:
                    self.target, self.state, self._buffer = self.position, "Alarm", b""
                    self._send_text(BANNER)
            elif byte in (ord("\n"), ord("\r")):
                line, self._buffer = self._buffer.decode(errors="replace").strip(), b""
                if line:
                    self._command(line)
            else:
                self._buffer += bytes([byte])

    def _reply(self, text: str) -> None:
        if self.drop_next_reply:
            self.drop_next_reply = False
            return
        self._send_text(text)

    def _command(self, line: str) -> None:
        self.lines_seen.append(line)
        upper = line.upper().replace(" ", "")
        if upper == "$H":
            self._home()
            return
        with self._lock:
            if upper == "$X":
                self.state = "Idle"
                self._reply("[MSG:Caution: Unlocked]\r\nok\r\n")
            elif upper.startswith(("G90", "G21", "G91")) and "X" not in upper:
                self._reply("ok\r\n")
            elif upper.startswith(("G0", "G1")):
                self._move(upper)
            elif upper.startswith("G4"):
                self._reply("ok\r\n")
            else:
                self._reply(f"error:{ERROR_UNSUPPORTED}\r\n")

    def _move(self, upper: str) -> None:
        if self.state == "Alarm":
            self._reply(f"error:{ERROR_LOCKED}\r\n")
            return
        x = re.search(r"X(-?[\d.]+)", upper)
        f = re.search(r"F([\d.]+)", upper)
        if f:
            self.feed = float(f.group(1))
        if x:
            target = float(x.group(1))
            if not 0.0 <= target <= self.max_travel:
                # GRBL checks a target against the travel before moving and alarms without moving
                self.state = "Alarm"
                self._reply("ok\r\n")
                self._send_text(f"ALARM:{ALARM_SOFT_LIMIT}\r\n")
                return
            self.target = target
            self.state = "Run" if self.target != self.position else self.state
        self._reply("ok\r\n")

    def _home(self) -> None:
        with self._lock:
            self.state, self.target, self.feed = "Home", 0.0, self.homing_rate
        while True:  # the reply to $H comes once the axis is home
            time.sleep(0.005)
            with self._lock:
                self._tick()
                if self.state == "Idle":
                    self.homed = True
                    self._reply("ok\r\n")
                    return
