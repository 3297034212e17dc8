"""Telemetry: PUB sockets owned by one thread, fed through a bounded queue.

Publishing never blocks the caller (the loop): when the queue is full the message is
dropped and counted.  Each message is two frames: the topic (ASCII) and a JSON object
that carries "topic", "time" (Unix seconds) and "seq" (per topic) besides its fields.

Memory is bounded in bytes, whoever subscribes: camera frames go out on their own socket
(`frame_endpoint`), at most one waits in the daemon (a newer one replaces it, counted as
dropped) and at most `FRAME_HWM` are queued for each subscriber; the small messages of the
telemetry socket queue at most `SNDHWM` per subscriber.  A subscriber that falls behind
loses messages, and sees it from the gaps in "seq".

Topics and their fields: aoctl/daemon/topics.py.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time

import numpy as np
import zmq

from aoctl.core.errors import InputError

from .messages import to_json
from .topics import TOPIC_MODELS

log = logging.getLogger("aoctl.telemetry")

TOPICS = tuple(TOPIC_MODELS)
_LOG_LEVELS = {"info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


SNDHWM = 1000  # small messages (a few kB at most) queued per subscriber
FRAME_HWM = 2  # frames (up to 4 MB each unbinned) queued per subscriber
SNDBUF_BYTES = 1 << 20  # the kernel's send buffer per connection


def _pub(context: zmq.Context, endpoint: str, hwm: int, configure, what: str) -> zmq.Socket:
    socket = context.socket(zmq.PUB)
    socket.setsockopt(zmq.LINGER, 0)
    socket.setsockopt(zmq.SNDHWM, hwm)
    socket.setsockopt(zmq.SNDBUF, SNDBUF_BYTES)
    if configure is not None:
        configure(socket)
    try:
        socket.bind(endpoint)
    except zmq.ZMQError as e:
        socket.close(linger=0)
        raise InputError(f"cannot bind the {what} endpoint {endpoint}: {e}") from None
    return socket


class Telemetry:
    def __init__(
        self,
        context: zmq.Context,
        endpoint: str,
        configure=None,
        queue_size: int = 10000,
        frame_endpoint: str | None = None,
    ) -> None:
        self._queue: queue.Queue[tuple | None] = queue.Queue(maxsize=queue_size)
        self.dropped = 0
        self.sent = 0
        self._seq: dict[str, int] = {}
        self._frame: tuple | None = None  # the one frame waiting to go out
        self._lock = threading.Lock()
        self._socket = _pub(context, endpoint, SNDHWM, configure, "telemetry")
        self.endpoint = self._socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self._frames = None
        self.frame_endpoint = None
        if frame_endpoint is not None:
            try:
                self._frames = _pub(context, frame_endpoint, FRAME_HWM, configure, "frame")
            except InputError:
                self._socket.close(linger=0)
                raise
            self.frame_endpoint = self._frames.getsockopt_string(zmq.LAST_ENDPOINT)
        self._thread = threading.Thread(target=self._run, name="aoctl-telemetry", daemon=True)
        self._thread.start()

    def _stamp(self, topic: str) -> dict:
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        return {"topic": topic, "time": time.time(), "seq": seq}

    def publish(self, topic: str, payload: dict) -> None:
        if topic not in TOPICS:
            raise ValueError(f"unknown telemetry topic {topic!r}")
        with self._lock:  # one lock for the sequence numbers of every topic
            stamp = self._stamp(topic)
        try:
            self._queue.put_nowait((topic, {**stamp, **payload}))
        except queue.Full:
            self.dropped += 1

    def publish_frame(self, header: dict, pixels: np.ndarray) -> None:
        """A camera frame on topic "frame" of the frame socket: header (FrameMessage fields), raw pixels.
        Only the newest frame waits; one it replaces is dropped (and counted)."""
        if self._frames is None:
            return
        body = np.ascontiguousarray(pixels, dtype="<u4")
        with self._lock:
            doc = {**self._stamp("frame"), **header, "shape": list(body.shape), "dtype": "<u4"}
            if self._frame is not None:
                self.dropped += 1
            self._frame = ("frame", doc, body.tobytes())
        try:
            self._queue.put_nowait(("frame-ready", None))
        except queue.Full:
            pass  # the frame waits in its slot; the next message wakes the thread

    def event(self, kind: str, message: str, level: str = "info", **fields) -> None:
        log.log(_LOG_LEVELS.get(level, logging.INFO), "%s: %s", kind, message)
        self.publish("event", {"kind": kind, "level": level, "message": message, **fields})

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=2.0)
        self._socket.close(linger=0)
        if self._frames is not None:
            self._frames.close(linger=0)

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            socket = self._socket
            if item[0] == "frame-ready":
                with self._lock:
                    item, self._frame = self._frame, None
                if item is None:
                    continue
                socket = self._frames
            topic, payload, *raw = item
            try:
                body = json.dumps(to_json(payload), allow_nan=False).encode()
                socket.send_multipart([topic.encode(), body, *raw], flags=zmq.NOBLOCK)
                self.sent += 1
            except zmq.Again:
                self.dropped += 1
            except (TypeError, ValueError, zmq.ZMQError) as e:  # a bad payload must not end telemetry
                log.error("telemetry: could not publish on %s: %s", topic, e)
