"""The command socket: a ROUTER serving JSON requests, one controlling client, the watchdog.

REQ clients (envelope: identity, empty frame, body) and DEALER clients (identity, body,
or identity, empty frame, body) both work.  Frames above max_message_bytes get a
"too_large" reply; above four times that libzmq drops the connection (ZMQ_MAXMSGSIZE),
so no client can make the daemon hold a huge message.  Bad requests of every kind get an
error reply and never reach the devices.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import zmq

from aoctl.core.errors import AoctlError

from . import messages as msg
from .messages import ProtocolError
from .security import ServerSecurity
from .settings import DaemonSettings
from .system import AOSystem
from .systemd import notify, watchdog_interval_s

log = logging.getLogger("aoctl.server")
HEARTBEAT_S = 1.0  # the "heartbeat" telemetry topic
AUTHORIZED_REFRESH_S = 1.0  # how often authorized_clients is checked for changes


@dataclass
class Holder:
    """The client holding control: its CURVE key (z85) or, without CURVE, its connection."""

    key: str
    since: float
    last_seen: float


class CommandServer:
    def __init__(
        self,
        context: zmq.Context,
        endpoint: str,
        system: AOSystem,
        config: DaemonSettings,
        security: ServerSecurity | None = None,
    ) -> None:
        self.system, self.config, self.security = system, config, security
        self.socket = context.socket(zmq.ROUTER)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.MAXMSGSIZE, 4 * config.max_message_bytes)
        self.socket.setsockopt(zmq.ROUTER_MANDATORY, 0)
        if security is not None:
            security.configure(self.socket)
        self.socket.bind(endpoint)
        self.endpoint = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self.holder: Holder | None = None
        self._shown: dict[str, str] = {}  # connection key -> its shown name
        self._salt = os.urandom(16)  # connection names shown to clients cannot be turned into routing ids
        self.shutdown_requested = False
        self.reload_requested = False  # SIGHUP: read authorized_clients again now
        self.handled = 0
        self._handlers = self._make_handlers()

    # --- the loop ----------------------------------------------------------------------
    def serve_forever(self, ready: Callable[[], None] | None = None) -> None:
        poller = zmq.Poller()
        poller.register(self.socket, zmq.POLLIN)
        watchdog = watchdog_interval_s()
        next_ping = next_heartbeat = next_refresh = 0.0
        if ready is not None:
            ready()
        while not self.shutdown_requested:
            if poller.poll(50):
                for _ in range(100):  # bounded: the watchdog and shutdown are checked between batches
                    try:
                        frames = self.socket.recv_multipart(zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        break
                    self._handle(frames)
                    if self.shutdown_requested:
                        break
            if self.security is not None and (self.reload_requested or time.monotonic() >= next_refresh):
                self.reload_requested = False
                next_refresh = time.monotonic() + AUTHORIZED_REFRESH_S
                if self.security.refresh():
                    keys = len(self.security.authorized)
                    self.system.telemetry.event("security", f"authorized_clients read again: {keys} keys", keys=keys)
            if time.monotonic() >= next_heartbeat:
                next_heartbeat = time.monotonic() + HEARTBEAT_S
                self.system.publish_heartbeat()
            if watchdog is not None and time.monotonic() >= next_ping:
                if self.system.alive():
                    notify("WATCHDOG=1")
                else:
                    log.error("loop thread not responding: watchdog pings withheld")
                next_ping = time.monotonic() + watchdog

    def close(self) -> None:
        self.socket.close(linger=0)

    # --- one message -------------------------------------------------------------------
    def _handle(self, frames: list[zmq.Frame]) -> None:
        if len(frames) < 2:
            return  # nothing to answer to
        delimiter = next((i for i, f in enumerate(frames) if i > 0 and len(f) == 0), None)
        envelope = frames[: delimiter + 1] if delimiter is not None else frames[:1]
        body = frames[len(envelope) :]
        client = self._client_key(frames[0], body[-1] if body else frames[0])
        reply = self._reply(client, body)
        try:
            self.socket.send_multipart([*(f.bytes for f in envelope), reply], zmq.NOBLOCK)
        except zmq.ZMQError as e:  # the peer went away or cannot take it: nothing to do
            log.debug("reply not sent: %s", e)
        self.handled += 1

    def _client_key(self, identity: zmq.Frame, frame: zmq.Frame) -> str:
        try:
            user = frame.get("User-Id")
        except (zmq.ZMQError, AttributeError):
            user = None
        return f"curve:{user}" if user else f"conn:{identity.bytes.hex()}"

    def _reply(self, client: str, body: list[zmq.Frame]) -> bytes:
        if len(body) != 1:
            return msg.error_reply(None, msg.BAD_REQUEST, f"a request is one frame, got {len(body)}")
        payload = body[0].bytes
        if client.startswith("curve:") and self.security is not None and not self.security.allows(client[6:]):
            return msg.error_reply(
                msg.readable_id(payload), msg.NOT_AUTHORIZED, "this client's key is no longer in authorized_clients"
            )
        if len(payload) > self.config.max_message_bytes:
            return msg.error_reply(
                msg.readable_id(payload),
                msg.TOO_LARGE,
                f"request of {len(payload)} bytes; the limit is {self.config.max_message_bytes}",
            )
        rid = None
        try:
            rid, request = msg.parse_request(payload)
            if self.shutdown_requested:
                raise ProtocolError(msg.SHUTTING_DOWN, "the daemon is shutting down")
            self._check_control(client, request.cmd)
            result = self._handlers[request.cmd](request, client)
            return msg.ok_reply(rid, result)
        except ProtocolError as e:
            return msg.error_reply(rid if rid is not None else e.rid, e.code, str(e))
        except AoctlError as e:
            return msg.error_reply(rid, msg.BAD_REQUEST, str(e))
        except Exception as e:  # noqa: BLE001 - one bad request never ends the daemon
            log.exception("request failed")
            return msg.error_reply(rid, msg.INTERNAL, f"{type(e).__name__}: {e}")

    # --- control -----------------------------------------------------------------------
    def shown(self, key: str) -> str:
        """A client as status and events name it: its CURVE key, or (without CURVE) an opaque name of
        its connection; the routing id itself is never shown, so no client can take it over."""
        if key.startswith("curve:"):
            return key
        name = self._shown.get(key)
        if name is None:
            if len(self._shown) > 4096:  # connections come and go: keep the cache bounded
                self._shown.clear()
            name = self._shown[key] = "conn#" + hashlib.sha256(self._salt + key.encode()).hexdigest()[:12]
        return name

    def _current_holder(self) -> Holder | None:
        h = self.holder
        if h is not None and time.monotonic() - h.last_seen > self.config.control_lease_s:
            who = self.shown(h.key)
            log.warning("control of %s lapsed after %.0f s without a request", who, self.config.control_lease_s)
            self.system.telemetry.event("control", f"control of {who} lapsed", "warning")
            self.holder = h = None
        return h

    def _check_control(self, client: str, cmd: str) -> None:
        h = self._current_holder()
        if h is not None and h.key == client:
            h.last_seen = time.monotonic()
        elif h is not None and cmd in msg.CONTROLLING:
            raise ProtocolError(
                msg.NOT_CONTROLLER, f"another client ({self.shown(h.key)}) holds control; {cmd} refused"
            )

    def _take(self, request: msg.ControlTake, client: str) -> dict:
        h = self._current_holder()
        if h is not None and h.key != client and not request.force:
            raise ProtocolError(
                msg.NOT_CONTROLLER, f"another client ({self.shown(h.key)}) holds control; force to take it"
            )
        if h is None or h.key != client:
            now = time.monotonic()
            self.holder = Holder(client, now, now)
            self.system.telemetry.event("control", f"control taken by {self.shown(client)}", forced=h is not None)
        return {"holder": self.shown(client)}

    def _release(self, request: msg.ControlRelease, client: str) -> dict:
        h = self._current_holder()
        if h is not None and h.key != client:
            raise ProtocolError(msg.NOT_CONTROLLER, f"control is held by {self.shown(h.key)}, not by this client")
        if h is not None:
            self.holder = None
            self.system.telemetry.event("control", f"control released by {self.shown(client)}")
        return {"holder": None}

    def _shutdown(self, request: msg.Shutdown, client: str) -> dict:
        self.shutdown_requested = True
        return {"stopping": True}

    def _status(self, request: msg.Status, client: str) -> dict:
        h = self._current_holder()
        return self.system.status.status() | {
            "control": {
                "holder": None if h is None else self.shown(h.key),
                "you": self.shown(client),
                "you_hold": h is not None and h.key == client,
                "lease_left_s": None
                if h is None
                else max(0.0, self.config.control_lease_s - (time.monotonic() - h.last_seen)),
            }
        }

    def _make_handlers(self) -> dict[str, Callable]:
        s = self.system
        return {
            "status": self._status,
            "describe": lambda r, c: s.status.describe(),
            "loop.start": lambda r, c: s.loop_commands.start(),
            "loop.stop": lambda r, c: s.loop_commands.stop(),
            "loop.gain": lambda r, c: s.loop_commands.gain(r.gain, r.leak),
            "mirror.flat": lambda r, c: s.mirror.flat(),
            "mirror.safe": lambda r, c: s.mirror.safe(by=self.shown(c)),
            "mirror.get": lambda r, c: s.mirror.get(),
            "wfs.slopes": lambda r, c: s.wfs.slopes(),
            "wfs.wavefront": lambda r, c: s.wfs.wavefront(),
            "reference.get": lambda r, c: s.reference.get(),
            "reference.set": lambda r, c: s.reference.set(r.coefficients, "set", r.note, client=self.shown(c)),
            "reference.reset": lambda r, c: s.reference.set([], "reset", client=self.shown(c)),
            "reference.history": lambda r, c: s.reference.history(r.limit),
            "reference.restore": lambda r, c: s.reference.restore(r.back, client=self.shown(c)),
            "shot.freeze": lambda r, c: s.shot.freeze(r.shot_id, r.window_s, client=self.shown(c)),
            "shot.release": lambda r, c: s.shot.release(),
            "interaction.measure": lambda r, c: s.calibration.interaction_measure(),
            "diversity.acquire": lambda r, c: s.calibration.diversity_acquire(r.diversity, r.frames_per_plane),
            "calibrate": lambda r, c: s.calibration.calibrate(r.iterations, r.modes, r.gain, client=self.shown(c)),
            "calibration.history": lambda r, c: s.calibration.history(r.limit),
            "job.status": lambda r, c: s.job_runner.status(r.job),
            "job.cancel": lambda r, c: s.job_runner.cancel(r.job),
            "telemetry.frames": lambda r, c: s.loop_commands.frames(r.wfs_every, r.binning),
            "control.take": self._take,
            "control.release": self._release,
            "shutdown": self._shutdown,
        }
