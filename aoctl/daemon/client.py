"""A Python client of the daemon: requests over a DEALER socket, telemetry from its PUB socket.

with DaemonClient(config.daemon) as c:
    c.request("loop.start")
    job = c.request("calibrate", iterations=9)
    result = c.wait_job(job["job"], on_progress=print)
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator

import zmq
from zmq.utils.monitor import recv_monitor_message

from aoctl.core.errors import AoctlError

from .security import client_configure
from .settings import DaemonSettings


class DaemonError(AoctlError):
    """The daemon answered with an error: its code and message."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code


class DaemonUnavailable(AoctlError):
    """No answer within the timeout."""


REFUSED_S = 1.0  # refused this long with no handshake: nobody listens (the daemon's own start takes longer)
START_HINT = "start one with `aoctl serve` (on a lab PC: `systemctl start aoctl`)"
_FAILED_HANDSHAKE = (
    zmq.EVENT_HANDSHAKE_FAILED_AUTH | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
)


class DaemonClient:
    def __init__(self, config: DaemonSettings, endpoint: str | None = None, timeout_s: float = 10.0) -> None:
        self.endpoint = endpoint or config.command_endpoint
        self.timeout_s = timeout_s
        self._context = zmq.Context.instance()
        self._socket = self._context.socket(zmq.DEALER)
        self._socket.setsockopt(zmq.LINGER, 0)
        # queue nothing for a connection not yet made: a request refused now is never delivered later,
        # when a daemon comes up (a stale loop.start must not run minutes after its client gave up)
        self._socket.setsockopt(zmq.IMMEDIATE, 1)
        client_configure(config)(self._socket)
        # the connection's fate (refused, handshake failed, up) tells a missing daemon from a slow one
        self._monitor = self._socket.get_monitor_socket(
            zmq.EVENT_CONNECT_RETRIED | zmq.EVENT_HANDSHAKE_SUCCEEDED | zmq.EVENT_DISCONNECTED | _FAILED_HANDSHAKE
        )
        self._link: str | None = None  # "refused", "handshake failed" or "up", from the monitor
        self._socket.connect(self.endpoint)

    def _link_state(self) -> str | None:
        while self._monitor.poll(0):
            event = recv_monitor_message(self._monitor)["event"]
            if event == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                self._link = "up"
            elif event & _FAILED_HANDSHAKE:
                self._link = "handshake failed"
            elif event == zmq.EVENT_DISCONNECTED:
                self._link = "down"
            elif event == zmq.EVENT_CONNECT_RETRIED and self._link != "up":
                self._link = "refused"
        return self._link

    def _unreachable(self, waited_s: float) -> DaemonUnavailable | None:
        """Why no request can be sent yet, once the monitor has made it plain; None while it may still come."""
        link = self._link_state()
        if link == "handshake failed":
            return DaemonUnavailable(
                f"the daemon at {self.endpoint} refused this client's CURVE handshake: check client_secret_key, "
                "server_public_key and that the key is in the daemon's authorized_clients"
            )
        if link == "refused" and waited_s >= REFUSED_S:
            return DaemonUnavailable(f"no daemon is listening at {self.endpoint} (connection refused); {START_HINT}")
        return None

    def request(self, cmd: str, timeout_s: float | None = None, **arguments) -> dict:
        """The result of one command; DaemonError for an error reply, DaemonUnavailable on timeout."""
        reply = self.raw({"id": uuid.uuid4().hex[:16], "cmd": cmd, **arguments}, timeout_s)
        if not reply.get("ok"):
            err = reply.get("error") or {}
            raise DaemonError(err.get("code", "?"), err.get("message", "no message"))
        return reply["result"]

    def raw(self, doc: dict, timeout_s: float | None = None) -> dict:
        """Send one request document, return the reply document with the same id."""
        wait_s = timeout_s or self.timeout_s
        deadline = time.monotonic() + wait_s
        # a DEALER with no connected peer (a refused CURVE handshake, a daemon not up) blocks in send:
        # wait for room as long as for an answer, then give up as on a missing answer
        start = time.monotonic()
        try:
            while not self._socket.poll(min(100.0, max(0.0, deadline - time.monotonic()) * 1e3), zmq.POLLOUT):
                why = self._unreachable(time.monotonic() - start)
                if why is not None:
                    raise why
                if time.monotonic() >= deadline:
                    raise zmq.Again()
            self._socket.send_multipart([b"", json.dumps(doc).encode()], zmq.NOBLOCK)
        except zmq.Again:
            raise DaemonUnavailable(
                f"cannot reach the daemon at {self.endpoint} within {wait_s:g} s (no connection); {START_HINT}"
            ) from None
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DaemonUnavailable(
                    f"no answer from the daemon at {self.endpoint} within {wait_s:g} s"
                    + ("" if self._link == "up" else f" (no connection); {START_HINT}")
                )
            if not self._socket.poll(min(left, 0.1) * 1e3):
                why = self._unreachable(time.monotonic() - start)
                if why is not None:
                    raise why
                continue
            frames = self._socket.recv_multipart()
            reply = json.loads(frames[-1])
            if reply.get("id") == doc.get("id"):
                return reply  # replies to earlier, timed-out requests are skipped

    def wait_job(self, job: str, on_progress: Callable[[dict], None] | None = None, poll_s: float = 0.25) -> dict:
        """Poll a job until it ends; each new progress item goes to on_progress; the job's final info."""
        seen = 0
        while True:
            info = self.request("job.status", job=job)
            for event in info["events"][seen:]:
                if on_progress is not None:
                    on_progress(event)
            seen = len(info["events"])
            if info["state"] != "running":
                return info
            time.sleep(poll_s)

    def close(self) -> None:
        self._socket.disable_monitor()
        self._monitor.close(linger=0)
        self._socket.close(linger=0)

    def __enter__(self) -> DaemonClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ReconnectingClient:
    """One client connection kept open for many requests from several threads (one at a time), connected
    afresh after the daemon stopped answering (a restarted daemon on the same endpoint)."""

    def __init__(self, config: DaemonSettings, timeout_s: float = 5.0) -> None:
        self.config, self.timeout_s = config, timeout_s
        self._lock = threading.Lock()
        self._client: DaemonClient | None = None

    def request(self, cmd: str, timeout_s: float | None = None, **arguments) -> dict:
        """As DaemonClient.request, on the kept connection."""
        with self._lock:
            if self._client is None:
                self._client = DaemonClient(self.config, timeout_s=self.timeout_s)
            try:
                return self._client.request(cmd, timeout_s, **arguments)
            except DaemonUnavailable:
                self._client.close()
                self._client = None
                raise

    @property
    def connected(self) -> bool:
        """Whether a connection is open (a request on a fresh one would come from a new client)."""
        return self._client is not None

    def close(self) -> None:
        with self._lock:
            if self._client is not None:
                self._client.close()
                self._client = None


def subscribe(
    config: DaemonSettings, topics: Iterable[str] = ("",), endpoint: str | None = None, timeout_s: float | None = None
) -> Iterator[tuple[str, dict]]:
    """(topic, message) from the telemetry socket, and from the frame socket when "frame" (or every
    topic, "") is asked for; stops after timeout_s without a message (None: never).

    A "frame" message carries its pixels as a numpy array under "pixels"."""
    topics = list(topics)
    context = zmq.Context.instance()
    sockets = []
    wanted = [(endpoint or config.telemetry_endpoint, [t for t in topics if t != "frame"])]
    if endpoint is None and any(t in ("", "frame") for t in topics):
        wanted.append((config.frame_endpoint, ["frame"]))
    poller = zmq.Poller()
    try:
        for address, subscriptions in wanted:
            if not subscriptions:
                continue
            socket = context.socket(zmq.SUB)
            socket.setsockopt(zmq.LINGER, 0)
            client_configure(config)(socket)
            socket.connect(address)
            for t in subscriptions:
                socket.setsockopt_string(zmq.SUBSCRIBE, t)
            poller.register(socket, zmq.POLLIN)
            sockets.append(socket)
        while True:
            ready = dict(poller.poll(None if timeout_s is None else timeout_s * 1e3))
            if not ready:
                return
            for socket in sockets:
                if socket not in ready:
                    continue
                topic, body, *raw = socket.recv_multipart()
                message = json.loads(body)
                if raw:  # a frame: the pixels follow the header
                    import numpy as np  # only a frame subscriber pays for numpy

                    message["pixels"] = np.frombuffer(raw[0], dtype=message["dtype"]).reshape(message["shape"])
                yield topic.decode(), message
    finally:
        for socket in sockets:
            socket.close(linger=0)
