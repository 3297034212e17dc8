"""An emulated bimorph HV controller on a link: its firmware (sim/hv_firmware.py) behind a
pseudo-terminal with the timing of a real one, or fed bytes directly (the fake USB backend).

The driver opens `emulator.port` (the pty's slave side) exactly as it would open
/dev/ttyUSB0.  Like a real controller the emulator answers after a latency (with jitter),
one request after another, and at a baud rate bytes take their line time; misbehaviours
(`misbehave`) make the next replies go missing, arrive late, twice, garbled, short, with a
wrong sequence number, or the link drop mid-reply.  Its watchdog and firmware ramps run on
their own clock, also when no host is connected (after a SIGKILL, say).
"""

from __future__ import annotations

import heapq
import itertools
import os
import select
import threading
import time
import tty

import numpy as np

from drivers.hv_frames import Frame, encode_reply, frame_time_s, request_scanner

from .hv_firmware import HVFirmware, Misbehaviour

__all__ = ["EmulatedHVController", "HVControllerEngine", "Misbehaviour"]

INTER_BYTE_S = 0.05  # an unfinished request is dropped after this much silence


class HVControllerEngine(HVFirmware):
    """The firmware with its misbehaviours, answering request bytes at once (`feed`)."""

    def __init__(self, n: int, **firmware) -> None:
        """`firmware`: the settings of HVFirmware (bits, fault_bits, version, max_reply_ms)."""
        super().__init__(n, now=time.monotonic(), **firmware)
        self._scanner = request_scanner()
        self.late_s = 0.3

    def feed(self, data: bytes) -> bytes:
        """Take request bytes; return the reply bytes they produce at once (possibly none)."""
        now = time.monotonic()
        self.tick(now)
        return b"".join(data for _, data in self._take(data, now))

    def _take(self, data: bytes, now: float) -> list[tuple[float, bytes]]:
        frames = self._scanner.feed(data)
        out = [(0.0, self.bad_checksum(seq)) for _, seq, _ in self._scanner.bad_checksums]
        self._scanner.bad_checksums.clear()
        for frame in frames:
            out += self.respond(frame, now)
        return out

    def respond(self, frame: Frame, now: float) -> list[tuple[float, bytes]]:
        """(delay s, bytes) to send for one request, after any planned misbehaviour."""
        mode = self.plan_next()
        if mode == "no_reply":  # lost on the line: never seen
            self.requests += 1
            self.log.append((frame.kind, "ignored"))
            return []
        reply = self.handle(frame, now, mode)
        if mode == "apply_silently":
            return []
        if mode == "garbled":
            reply = reply[:1] + bytes([reply[1] ^ 0xFF]) + reply[2:]
        elif mode == "short":
            reply = reply[: len(reply) // 2]
        elif mode == "wrong_seq":
            reply = encode_reply(reply[1], frame.seq ^ 0x80, reply[4:-2], reply[3])
        elif mode == "duplicate":
            return [(0.0, reply), (0.0, reply)]
        elif mode == "late":
            return [(self.late_s, reply)]
        elif mode == "disconnect":
            self.disconnected = True
            return [(0.0, reply[: len(reply) // 2])]
        return [(0.0, reply)]


class EmulatedHVController(HVControllerEngine):
    """The engine behind a pseudo-terminal with latency, jitter and line time; `port` is its device."""

    def __init__(
        self,
        n: int,
        latency_s: float = 0.0,
        jitter_s: float = 0.0,
        baudrate: int | None = None,
        seed: int = 0,
        **firmware,
    ) -> None:
        """Replies after latency_s (+- jitter_s, uniform) and the line time at `baudrate` (None: none);
        `firmware`: the settings of HVFirmware (bits, fault_bits, version, max_reply_ms)."""
        super().__init__(n, **firmware)
        self.latency_s, self.jitter_s, self.baudrate = latency_s, jitter_s, baudrate
        self._rng = np.random.default_rng(seed)
        self._master, slave = os.openpty()
        tty.setraw(slave)
        self.port = os.ttyname(slave)
        # not kept open: as on a real port, the tty is closed whenever no host holds it (its exclusive-open
        # flag goes with the last close, and no other process seems to hold the port); the master reads
        # EIO meanwhile
        os.close(slave)
        self._slave = -1
        self._stop = threading.Event()
        self._events: list = []
        self._order = itertools.count()
        self._busy_until = 0.0
        self._thread = threading.Thread(target=self._serve, name="hv-emulator", daemon=True)

    def __enter__(self) -> EmulatedHVController:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> EmulatedHVController:
        return self.__enter__()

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

    def _line(self, n_bytes: int) -> float:
        return 0.0 if self.baudrate is None else frame_time_s(n_bytes, self.baudrate)

    def _latency(self) -> float:
        jitter = self._rng.uniform(-self.jitter_s, self.jitter_s) if self.jitter_s else 0.0
        return max(0.0, self.latency_s + jitter)

    def _push(self, t: float, kind: str, data) -> None:
        heapq.heappush(self._events, (t, next(self._order), kind, data))

    def _receive(self, data: bytes, now: float) -> None:
        """Frames that arrived: each processed after the ones before it and the controller's latency."""
        arrived = now + self._line(len(data))
        frames = self._scanner.feed(data)
        for _, seq, _ in self._scanner.bad_checksums:
            self._push(arrived + self._latency(), "send", [(0.0, self.bad_checksum(seq))])
        self._scanner.bad_checksums.clear()
        self._schedule(frames, arrived)

    def _schedule(self, frames: list[Frame], arrived: float) -> None:
        for frame in frames:
            at = max(arrived, self._busy_until) + self._latency()
            self._busy_until = at
            self._push(at, "process", frame)

    def _serve(self) -> None:
        last_rx = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            due = [t for t in (self._events[0][0] if self._events else None, self.next_event()) if t is not None]
            wait = min([0.02] + [max(0.0, t - now) for t in due])
            link = self._master >= 0 and not self.disconnected
            if link:
                try:
                    readable, _, _ = select.select([self._master], [], [], wait)
                    now = time.monotonic()
                    if readable:
                        self._receive(os.read(self._master, 4096), now)
                        last_rx = now
                    elif self._scanner.partial() and now - last_rx > INTER_BYTE_S:
                        self._schedule(self._scanner.drop(), now)
                except OSError:  # no host has the port open
                    link = False
                    time.sleep(max(wait, 0.005))
            else:
                time.sleep(wait)
                now = time.monotonic()
            while self._events and self._events[0][0] <= now:
                t, _, kind, data = heapq.heappop(self._events)
                if kind == "process":
                    for delay, reply in self.respond(data, t):
                        if delay:
                            self._busy_until = max(self._busy_until, t + delay)
                        self._push(t + delay + self._line(len(reply)), "write", reply)
                elif kind == "send":
                    for delay, reply in data:
                        self._push(t + delay + self._line(len(reply)), "write", reply)
                elif link:
                    try:
                        os.write(self._master, data)
                    except OSError:
                        link = False
            self.tick(now)
            if self.disconnected and self._master >= 0:  # the cable is pulled mid-reply
                self._flush_writes()
                self._close_fds()

    def _flush_writes(self) -> None:
        for _, _, kind, data in sorted(self._events):
            if kind == "write":
                try:
                    os.write(self._master, data)
                except OSError:
                    return
        self._events.clear()
