"""An emulated bimorph HV controller on a pseudo-terminal, speaking drivers.hv_protocol.

The driver opens `emulator.port` (the pty's slave side) exactly as it would open
/dev/ttyUSB0.  `HVControllerEngine` is the same controller without a link (the fake USB
backend of the tests drives it).  The emulator parses frames, checks CRC, length and code range, latches
whole frames only, and can be told to misbehave for the next requests: no reply, NAK,
garbled or short replies, a fault status, applying a frame without answering, or
disconnecting in the middle of a reply.
"""

from __future__ import annotations

import os
import select
import struct
import threading
import tty
from collections.abc import Callable
from typing import Literal

import numpy as np

from drivers.hv_protocol import (
    ACK,
    NAK,
    READ,
    REQUEST_START,
    SET,
    STATUS,
    crc16,
    encode_reply,
)

Misbehaviour = Literal[
    "no_reply", "nak_checksum", "nak_busy", "nak_fault", "garbled", "short", "apply_silently", "disconnect", "bad_echo"
]


class HVControllerEngine:
    """The controller's logic, independent of the link: feed() request bytes, collect reply bytes."""

    def __init__(self, n: int, bits: int = 16, fault_bits: int = 0) -> None:
        self.n, self.max_code = n, 2**bits - 1
        self.codes = np.full(n, (self.max_code + 1) // 2, dtype=np.int64)
        self.fault_bits = fault_bits
        self.frames_applied = 0
        self.requests = 0
        self.log: list[tuple[int, str]] = []  # (command, outcome)
        self._plan: list[Misbehaviour] = []
        self._lock = threading.Lock()
        self._buffer = b""
        self._out: list[bytes] = []
        self.disconnected = False  # set by the "disconnect" misbehaviour: the link must drop
        self.on_apply: Callable[[np.ndarray], None] | None = None

    def feed(self, data: bytes) -> bytes:
        """Take request bytes; return the reply bytes they produce (possibly none)."""
        self._buffer = self._handle(self._buffer + data)
        out, self._out = b"".join(self._out), []
        return out

    def misbehave(self, mode: Misbehaviour, times: int = 1) -> None:
        """Misbehave in `mode` for the next `times` requests."""
        with self._lock:
            self._plan += [mode] * times

    def volts(self, min_v: float = -300.0, max_v: float = 300.0) -> np.ndarray:
        return min_v + self.codes * (max_v - min_v) / self.max_code

    # --- protocol -----------------------------------------------------------------------
    def _handle(self, buf: bytes) -> bytes:
        while buf:
            start = buf.find(bytes([REQUEST_START]))
            if start < 0:
                return b""
            buf = buf[start:]
            if len(buf) < 4:
                return buf
            cmd, seq, n = buf[1], buf[2], buf[3]
            size = 4 + (2 * n if cmd == SET else 0) + 2
            if len(buf) < size:
                return buf
            frame, buf = buf[:size], buf[size:]
            self._request(cmd, seq, n, frame)
        return buf

    def _send(self, data: bytes) -> None:
        self._out.append(data)

    def _request(self, cmd: int, seq: int, n: int, frame: bytes) -> None:
        self.requests += 1
        with self._lock:
            mode = self._plan.pop(0) if self._plan else None
        body, crc = frame[1:-2], struct.unpack(">H", frame[-2:])[0]
        if mode == "no_reply":
            self.log.append((cmd, "ignored"))
            return
        if mode in ("nak_checksum", "nak_busy", "nak_fault") or crc16(body) != crc:
            code = {"nak_busy": 4, "nak_fault": 5}.get(mode, 1)
            self.log.append((cmd, f"nak {code}"))
            self._send(encode_reply(NAK, seq, bytes([code]), 1))
            return
        if cmd == STATUS:
            reply = encode_reply(ACK, seq, struct.pack(">H", self.fault_bits), 1)
        elif cmd == READ:
            reply = encode_reply(ACK, seq, self.codes.astype(">u2").tobytes(), self.n)
        elif cmd == SET:
            if n != self.n:
                self._send(encode_reply(NAK, seq, bytes([2]), 1))
                return
            codes = np.frombuffer(frame[4:-2], dtype=">u2").astype(np.int64)
            if np.any(codes > self.max_code):
                self._send(encode_reply(NAK, seq, bytes([3]), 1))
                return
            self.codes = codes  # the whole frame at once
            self.frames_applied += 1
            if self.on_apply is not None:
                self.on_apply(codes)
            echo = codes.copy()
            if mode == "bad_echo":
                echo[0] ^= 1
            reply = encode_reply(ACK, seq, echo.astype(">u2").tobytes(), self.n)
        else:
            self._send(encode_reply(NAK, seq, bytes([6]), 1))
            return
        self.log.append((cmd, mode or "ok"))
        if mode == "apply_silently":
            return
        if mode == "garbled":
            reply = bytes([reply[0]]) + bytes([reply[1] ^ 0xFF]) + reply[2:]
        elif mode == "short":
            reply = reply[: len(reply) // 2]
        elif mode == "disconnect":
            self._send(reply[: len(reply) // 2])
            self.disconnected = True
            return
        self._send(reply)


class EmulatedHVController(HVControllerEngine):
    """The engine behind a pseudo-terminal; `port` is the device path the driver opens."""

    def __init__(self, n: int, bits: int = 16, fault_bits: int = 0) -> None:
        super().__init__(n, bits, fault_bits)
        self._master, slave = os.openpty()
        tty.setraw(slave)
        self.port = os.ttyname(slave)
        self._slave = slave  # kept open so the pty survives until the driver opens it
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="hv-emulator", daemon=True)

    def __enter__(self) -> EmulatedHVController:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self._close_fds()

    def _close_fds(self) -> None:
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self._master = self._slave = -1

    def _serve(self) -> None:
        while not self._stop.is_set():
            r, _, _ = select.select([self._master], [], [], 0.02)
            if not r:
                continue
            try:
                reply = self.feed(os.read(self._master, 4096))
                if reply:
                    os.write(self._master, reply)
            except OSError:
                return
            if self.disconnected:  # the cable is pulled mid-reply
                self._close_fds()
                return
