"""Telemetry: a PUB socket owned by one thread, fed through a bounded queue.

Publishing never blocks the caller (the loop): when the queue is full the message is
dropped and counted.  Each message is two frames: the topic (ASCII) and a JSON object
that carries "topic" and "time" (Unix seconds) besides its fields.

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

from .messages import to_json
from .topics import TOPIC_MODELS

log = logging.getLogger("aoctl.telemetry")

TOPICS = tuple(TOPIC_MODELS)
_LOG_LEVELS = {"info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


class Telemetry:
    def __init__(self, context: zmq.Context, endpoint: str, configure=None, queue_size: int = 10000) -> None:
        self._queue: queue.Queue[tuple | None] = queue.Queue(maxsize=queue_size)
        self.dropped = 0
        self.sent = 0
        self._socket = context.socket(zmq.PUB)
        self._socket.setsockopt(zmq.LINGER, 0)
        self._socket.setsockopt(zmq.SNDHWM, 1000)
        if configure is not None:
            configure(self._socket)
        self._socket.bind(endpoint)
        self.endpoint = self._socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self._thread = threading.Thread(target=self._run, name="aoctl-telemetry", daemon=True)
        self._thread.start()

    def publish(self, topic: str, payload: dict) -> None:
        if topic not in TOPICS:
            raise ValueError(f"unknown telemetry topic {topic!r}")
        try:
            self._queue.put_nowait((topic, {"topic": topic, "time": time.time(), **payload}))
        except queue.Full:
            self.dropped += 1

    def publish_frame(self, header: dict, pixels: np.ndarray) -> None:
        """A camera frame on topic "frame": header (FrameMessage fields) and the raw pixels."""
        body = np.ascontiguousarray(pixels, dtype="<u4")
        doc = {"topic": "frame", "time": time.time(), **header, "shape": list(body.shape), "dtype": "<u4"}
        try:
            self._queue.put_nowait(("frame", doc, body.tobytes()))
        except queue.Full:
            self.dropped += 1

    def event(self, kind: str, message: str, level: str = "info", **fields) -> None:
        log.log(_LOG_LEVELS.get(level, logging.INFO), "%s: %s", kind, message)
        self.publish("event", {"kind": kind, "level": level, "message": message, **fields})

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=2.0)
        self._socket.close(linger=0)

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            topic, payload, *raw = item
            try:
                body = json.dumps(to_json(payload), allow_nan=False).encode()
                self._socket.send_multipart([topic.encode(), body, *raw], flags=zmq.NOBLOCK)
                self.sent += 1
            except zmq.Again:
                self.dropped += 1
            except (TypeError, ValueError, zmq.ZMQError) as e:  # a bad payload must not end telemetry
                log.error("telemetry: could not publish on %s: %s", topic, e)
