"""What every control-system bridge needs from the daemon: its status polled, the job it runs followed,
its events heard, its commands sent, and all of it surviving the daemon's restarts.

A bridge (EPICS, Tango) is a client of `aoctl serve` in a process of its own. `DaemonFollower`
runs two threads: one polls `status` every `period_s` (and `job.status` of the job in view),
one subscribes to the `event` and `heartbeat` topics; an event (the loop started, a fault, a
job ended) asks for a poll at once, no sooner than EARLIEST_POLL_S after the last, so that a
change reaches the bridge in milliseconds rather than at the next period. Each result goes to `on_update(kind, doc)`:

    "status"    the status reply (the daemon answers)
    "job"       the job in view: the running one, else the last one this bridge started
    "down"      the daemon does not answer: the reason, one line, with the endpoint
    "restarted" a new daemon process answers (its pid): what was shown of the old one's job is stale
    "event"     a telemetry event; "heartbeat" the heartbeat message

An error reply is an answer (the daemon is up). A restart is seen by a new pid or an uptime that
went back: a job of the old daemon is forgotten, as is a job the daemon no longer knows (not_found).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from typing import Any

from aoctl.daemon.client import DaemonClient, DaemonError, DaemonUnavailable, ReconnectingClient, subscribe
from aoctl.daemon.settings import DaemonSettings

log = logging.getLogger("aoctl.bridge")

STATUS_PERIOD_S = 0.5  # how often status is polled: the rate of every status-fed PV or attribute
EARLIEST_POLL_S = 0.1  # an event asks for a poll at once, but never sooner than this after the last


def unanswered(daemon: DaemonSettings, timeout_s: float = 2.0) -> str | None:
    """None if the daemon answers status now, else why not (one line): for a bridge's first words."""
    try:
        with DaemonClient(daemon, timeout_s=timeout_s) as c:
            c.request("status")
    except (DaemonUnavailable, DaemonError) as e:
        return str(e)
    return None


class DaemonFollower:
    def __init__(
        self,
        daemon: DaemonSettings,
        on_update: Callable[[str, Any], None],
        period_s: float = STATUS_PERIOD_S,
        request_timeout_s: float = 2.0,
        also: tuple[str, ...] = (),
        thread_context: Callable[[], AbstractContextManager] = nullcontext,
    ) -> None:
        """`also`: read-only commands polled with status, each delivered under its own name ("mirror.get");
        `thread_context`: entered by each thread for its life (Tango's EnsureOmniThread)."""
        self.daemon, self.on_update, self.period_s = daemon, on_update, period_s
        self.request_timeout_s, self.also, self.thread_context = request_timeout_s, also, thread_context
        self._job: str | None = None  # the last job this bridge started, until the daemon forgets it
        self._pid: int | None = None  # the daemon process answering, and its uptime: to see a restart
        self._uptime = 0.0
        self._stop = threading.Event()
        self._wake = threading.Event()  # an event came: poll now (what changed is in status)
        self._threads: list[threading.Thread] = []
        self.up = False
        self.running: str | None = None  # the job the daemon runs now, as the last status said

    @property
    def job_in_view(self) -> str | None:
        """The running job, else the last one this bridge started (what a cancel is for)."""
        return self.running or self._job

    def start(self) -> None:
        for target, name in ((self._poll, "status"), (self._listen, "events")):
            t = threading.Thread(target=target, name=f"aoctl-bridge-{name}", daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self, join_s: float = 6.0) -> None:
        """Stop both threads and wait for them (a bridge tearing down must not be called back after)."""
        self._stop.set()
        self._wake.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(join_s)

    def started_job(self, job: str) -> None:
        """A job this bridge started: followed after it ends, until another starts."""
        self._job = job

    # --- threads -----------------------------------------------------------------------
    def _poll(self) -> None:
        with self.thread_context():
            self._poll_forever()

    def _poll_forever(self) -> None:
        client: DaemonClient | None = None
        while not self._stop.is_set():
            started = time.monotonic()
            try:
                if client is None:
                    client = DaemonClient(self.daemon, timeout_s=self.request_timeout_s)
                self._poll_once(client)
                if self._stop.is_set():
                    break
            except (DaemonUnavailable, OSError) as e:
                if self.up:
                    log.warning("the daemon stopped answering: %s", e)
                self.up, self.running = False, None
                self.on_update("down", str(e))
                if client is not None:
                    client.close()
                client = None  # a fresh connection: the next daemon may come up on the same endpoint
            except Exception:  # noqa: BLE001 - one bad update must not end the bridge
                log.exception("status poll failed")
            self._stop.wait(EARLIEST_POLL_S)
            self._wake.wait(max(0.0, self.period_s - (time.monotonic() - started)))
            self._wake.clear()
        if client is not None:
            client.close()

    def _poll_once(self, client: DaemonClient) -> None:
        status = client.request("status")
        pid, uptime = status["daemon"]["pid"], status["daemon"]["uptime_s"]
        if pid != self._pid or uptime < self._uptime:  # a new process, or the same pid serving afresh
            if self._pid is not None:
                log.info("the daemon restarted (pid %s -> %s)", self._pid, pid)
                self.on_update("restarted", pid)
            self._pid, self._job = pid, None  # the old daemon's jobs are gone with it
        self._uptime = uptime
        if not self.up:
            log.info("the daemon answers at %s", client.endpoint)
        self.up = True
        self.on_update("status", status)
        for cmd in self.also:
            self.on_update(cmd, client.request(cmd))
        running = self.running = (status.get("job") or {}).get("job")
        job = running or self._job
        if job is None:
            return
        try:
            self.on_update("job", client.request("job.status", job=job))
        except DaemonError as e:
            if e.code != "not_found":
                raise
            if job == self._job:
                self._job = None

    def _listen(self) -> None:
        with self.thread_context():
            self._listen_forever()

    def _listen_forever(self) -> None:
        while not self._stop.is_set():
            try:
                for topic, message in subscribe(self.daemon, ["event", "heartbeat"], timeout_s=5.0):
                    if self._stop.is_set():
                        return
                    self.on_update(topic, message)
                    if topic == "event":
                        self._wake.set()
            except Exception as e:  # noqa: BLE001 - subscribe again after any socket trouble
                log.warning("telemetry subscription lost (%s); subscribing again", e)
                self._stop.wait(1.0)


class DaemonCommands:
    """The bridge's command connection: one request at a time, the jobs it starts handed to the follower."""

    def __init__(self, daemon: DaemonSettings, follower: DaemonFollower, timeout_s: float = 5.0) -> None:
        self.follower = follower
        self._client = ReconnectingClient(daemon, timeout_s)

    def send(self, cmd: str, **arguments) -> dict:
        """The daemon's result; DaemonError (its refusal) or DaemonUnavailable otherwise."""
        result = self._client.request(cmd, **arguments)
        if isinstance(result, dict) and "job" in result and result.get("state") == "running":
            self.follower.started_job(result["job"])
        return result

    def close(self) -> None:
        self._client.close()
