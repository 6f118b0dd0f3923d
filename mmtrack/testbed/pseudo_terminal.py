"""A device double on a pseudo-terminal: what the simulated servo and rail controller share.

A subclass sets its state, then calls :meth:`start`; the serving thread runs its
physics (:meth:`_tick`, under the lock) every few milliseconds and hands what
the driver wrote to :meth:`_receive`. The driver opens :attr:`port`, the slave
end, as it would the real device's serial port.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty


class PseudoTerminalDevice:
    #: how often the physics runs when the driver is silent, seconds
    TICK_S = 0.005

    def __init__(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._running = True
        self._lock = threading.Lock()
        self._last = time.monotonic()
        self._thread = threading.Thread(target=self._serve, daemon=True)

    def start(self) -> None:
        self._last = time.monotonic()
        self._thread.start()

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=2)
        os.close(self._master)
        os.close(self._slave)

    def __enter__(self):  # noqa: ANN204 - the subclass's own type
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _send(self, data: bytes) -> None:
        os.write(self._master, data)

    def _tick(self) -> None:
        """Advance the device's physics to now (called with the lock held)."""

    def _receive(self, data: bytes) -> None:  # pragma: no cover - every device answers something
        raise NotImplementedError

    def _serve(self) -> None:
        while self._running:
            ready, _, _ = select.select([self._master], [], [], self.TICK_S)
            with self._lock:
                self._tick()
            if not ready:
                continue
            try:
                data = os.read(self._master, 1024)
            except OSError:
                return
            self._receive(data)
