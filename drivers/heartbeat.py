"""The host's heartbeat to a controller watchdog: a thread that keeps an idle link alive.

Any valid frame feeds the controller's watchdog; this thread sends a HEARTBEAT only when the
link has been quiet for `period_s`, so it costs nothing while the loop is writing.  It proves
that this process and its link are alive, nothing more (the systemd watchdog covers the loop).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from .errors import DeviceError

log = logging.getLogger("aoctl.drivers.hv")


class Heartbeat:
    """Calls `beat()` whenever `quiet_since()` is `period_s` ago; remembers the last failure."""

    def __init__(self, beat: Callable[[], None], quiet_since: Callable[[], float], period_s: float, name: str) -> None:
        self._beat, self._quiet_since, self.period_s = beat, quiet_since, period_s
        self.error: str | None = None
        self.beats = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"{name}-heartbeat", daemon=True)

    def start(self) -> Heartbeat:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(5.0)

    def _run(self) -> None:
        while not self._stop.wait(self.period_s / 4):
            if time.monotonic() - self._quiet_since() < self.period_s:
                continue
            try:
                self._beat()
                self.beats += 1
                if self.error is not None:
                    log.warning("heartbeat to the controller answered again")
                self.error = None
            except DeviceError as e:
                if self.error is None:
                    log.error("heartbeat to the controller failed: %s (its watchdog will ramp it to safe)", e)
                self.error = str(e)
