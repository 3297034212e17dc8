"""The host's heartbeat to a controller watchdog, fed only while the control path is alive.

Any valid frame feeds the controller's watchdog; the heartbeat thread sends a HEARTBEAT when
the link has been quiet for `period_s`, so it costs nothing while the loop is writing.  A
thread that beats on its own would prove only that the process runs: the loop could hang in
a camera read or a deadlock while the heartbeat kept the mirror armed at its last vector.  So
it beats only while a `Lease` runs, which the control path renews (every confirmed write,
every pass of the daemon's loop thread, every step of a calibration) or takes for a bounded
computation (`Lease.hold`).  A control path silent for longer than its lease stops the
heartbeat, and the controller's watchdog ramps the mirror to safe (docs/hv_protocol.md,
"What the heartbeat certifies").
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from .errors import DeviceError

log = logging.getLogger("aoctl.drivers.hv")


class Lease:
    """Until when the control path has vouched that it is alive (time.monotonic() seconds)."""

    def __init__(self, lease_s: float) -> None:
        if not lease_s > 0:
            raise ValueError("a lease must be longer than 0 s")
        self.lease_s = lease_s
        self._until = time.monotonic() + lease_s
        self._lock = threading.Lock()

    def renew(self) -> None:
        """The control path is alive and will renew again within lease_s."""
        with self._lock:
            self._until = max(self._until, time.monotonic() + self.lease_s)

    @contextmanager
    def hold(self, for_s: float) -> Iterator[None]:
        """A computation of at most `for_s` seconds that cannot renew on its way (a reconstruction)."""
        with self._lock:
            self._until = max(self._until, time.monotonic() + for_s)
        try:
            yield
        finally:
            with self._lock:  # the hold ends with the computation: a fresh lease from now, no more
                self._until = time.monotonic() + self.lease_s

    def remaining_s(self) -> float:
        return self._until - time.monotonic()

    def expired(self) -> bool:
        return self.remaining_s() < 0


class Heartbeat:
    """Calls `beat()` whenever `quiet_since()` is `period_s` ago and `lease` runs; remembers the last
    failure, and whether it stopped because the lease lapsed (`lapsed`)."""

    def __init__(
        self,
        beat: Callable[[], None],
        quiet_since: Callable[[], float],
        period_s: float,
        name: str,
        lease: Lease | None = None,
    ) -> None:
        self._beat, self._quiet_since, self.period_s, self.lease = beat, quiet_since, period_s, lease
        self.error: str | None = None
        self.lapsed = False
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
            if self.lease is not None and self.lease.expired():
                if not self.lapsed:
                    log.error(
                        "the control path has been silent for more than its %g s lease: heartbeat stopped, the "
                        "controller's watchdog will ramp the mirror to safe", self.lease.lease_s,
                    )  # fmt: skip
                self.lapsed = True
                continue
            if self.lapsed:
                log.warning("the control path is alive again: heartbeat resumed")
                self.lapsed = False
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
