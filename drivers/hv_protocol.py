"""Host side of the bimorph HV controller protocol (docs/hv_protocol.md) on one byte link.

`HVProtocol` sends one request at a time (a lock serialises the caller and the heartbeat
thread) and keeps the link in sync with the controller whatever it answers:

- every reply is matched by its sequence number; a reply to an earlier request, late or
  duplicated, is discarded, never taken for this one;
- the tries of one request are the same absolute frame, so a late reply to any of them
  answers it; the replies still owed to earlier tries are drained (for at most one reply
  time) before the next request, so a late controller never falls behind for good;
- garbage, short frames and frames with a bad CRC are dropped byte by byte until a valid
  frame starts (`FrameScanner`); an unfinished frame is dropped after `inter_byte_s` of
  silence;
- retries only where a resend is safe (a timeout, or a NAK for checksum or busy).

About 320 lines: the link's rules (retries, stale replies, draining, sequence matching) share one
state machine and are kept together with the page that specifies them (docs/hv_protocol.md).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .errors import DeviceError, DeviceFault, DeviceTimeout, OutOfRange
from .hv_frames import (
    ACK,
    ARM,
    CAP_ARM,
    CAP_LIMITS,
    CAP_WATCHDOG,
    CLEAR,
    COMMAND_NAMES,
    FAULT_BITS,
    FLAG_BITS,
    HEARTBEAT,
    LIMITS,
    NAK_BUSY,
    NAK_CODES,
    NAK_RANGE,
    NAK_UNKNOWN,
    READ,
    RETRY_NAKS,
    SET,
    STATUS,
    VERSION,
    WATCHDOG,
    Frame,
    encode_request,
    frame_time_s,
    reply_scanner,
)

MAX_ELECTRODES = 254  # a LIMITS table carries the table id and one word per electrode


class Transport(Protocol):
    """A byte link: serial port, USB bulk endpoints, or a test double."""

    def write(self, data: bytes) -> None: ...

    def read_some(self, timeout_s: float) -> bytes:
        """What has arrived, waiting up to timeout_s for the first byte (b"" if none came).
        DeviceDisconnected if the link is gone."""
        ...

    def discard_input(self) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class ControllerVersion:
    """VERSION: protocol (major, minor), capabilities, electrodes, the controller's reply-time bound."""

    major: int
    minor: int
    capabilities: int
    electrodes: int
    max_reply_ms: int

    @property
    def watchdog(self) -> bool:
        return bool(self.capabilities & CAP_WATCHDOG)

    @property
    def firmware_limits(self) -> bool:
        return bool(self.capabilities & CAP_LIMITS)

    @property
    def arm(self) -> bool:
        return bool(self.capabilities & CAP_ARM)


V1 = ControllerVersion(1, 0, 0, 0, 0)  # a controller that does not know VERSION


@dataclass(frozen=True)
class ControllerStatus:
    """STATUS decoded: the sticky fault bits and (v2) the state flags."""

    fault_bits: int
    flag_bits: int | None = None

    @property
    def faults(self) -> list[str]:
        return [name for _, name in named_bits(self.fault_bits, FAULT_BITS, "unknown fault bit")]

    @property
    def flags(self) -> list[str]:
        return [] if self.flag_bits is None else [name for _, name in named_bits(self.flag_bits, FLAG_BITS)]


def named_bits(bits: int, names: dict[int, str], unknown: str = "unknown bit") -> list[tuple[int, str]]:
    """(bit, name) of each bit set in a 16-bit word; a bit with no name is `unknown` and its number."""
    return [(b, names.get(b, f"{unknown} {b}")) for b in range(16) if bits >> b & 1]


@dataclass
class LinkCounters:
    """What the link had to repair (for status and the safety campaign)."""

    requests: int = 0
    retries: int = 0
    stale_replies: int = 0
    dropped_partial: int = 0
    naks: dict[int, int] = field(default_factory=dict)


class HVProtocol:
    """Host side of the protocol on one transport."""

    def __init__(
        self,
        transport: Transport,
        n: int,
        timeout_s: float = 0.5,
        retries: int = 2,
        baudrate: int | None = None,
        inter_byte_s: float = 0.05,
    ) -> None:
        if not 1 <= n <= MAX_ELECTRODES:
            raise ValueError(f"the protocol carries 1..{MAX_ELECTRODES} channels, got {n}")
        self.transport, self.n = transport, n
        self.timeout_s, self.retries = timeout_s, retries
        self.baudrate, self.inter_byte_s = baudrate, inter_byte_s
        self.lock = threading.RLock()
        self.counters = LinkCounters()
        self.last_exchange = time.monotonic()
        self._seq = 0
        self._scanner = reply_scanner()
        self._ready: list[Frame] = []
        self._owed: dict[int, float] = {}  # sequence numbers sent and not answered yet -> time sent

    # --- link --------------------------------------------------------------------------
    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFF
        return self._seq

    def _line_s(self, n_bytes: int) -> float:
        return 0.0 if self.baudrate is None else frame_time_s(n_bytes, self.baudrate)

    def _next_frame(self, deadline: float) -> Frame | None:
        """The next valid frame before `deadline`, or None."""
        while not self._ready:
            now = time.monotonic()
            if now >= deadline:
                return None
            wait = deadline - now
            if self._scanner.partial():
                wait = min(wait, self.inter_byte_s)
            data = self.transport.read_some(wait)
            if data:
                self._ready += self._scanner.feed(data)
            elif self._scanner.partial() and time.monotonic() < deadline:
                self.counters.dropped_partial += 1  # the rest of a frame never came
                self._ready += self._scanner.drop()
        return self._ready.pop(0)

    def _drain(self) -> None:
        """Read and discard the replies still owed to earlier tries; one not come within a reply
        time of its request is taken as lost."""
        while self._owed:
            frame = self._next_frame(min(self._owed.values()) + self.timeout_s)
            if frame is None:
                break
            self._owed.pop(frame.seq, None)
            self.counters.stale_replies += 1
        self._owed.clear()

    def resync(self) -> None:
        """Forget everything pending on the link: owed replies, partial frames, buffered input."""
        with self.lock:
            self._owed.clear()
            self._ready.clear()
            self._scanner.buffer = b""
            self.transport.discard_input()

    def _exchange(self, cmd: int, n: int, payload=None, reply_words: int = 1) -> Frame:
        """One request with bounded retries of the failures after which a resend is safe; its ACK."""
        name = COMMAND_NAMES.get(cmd, f"0x{cmd:02X}")
        with self.lock:
            self._drain()
            self.counters.requests += 1
            sent: set[int] = set()
            last: DeviceError | None = None
            for attempt in range(self.retries + 1):
                if attempt:
                    self.counters.retries += 1
                seq = self._next_seq()
                frame = encode_request(cmd, seq, n, payload)
                self._owed[seq] = time.monotonic()
                sent.add(seq)
                self.transport.write(frame)
                self.last_exchange = time.monotonic()
                deadline = self.last_exchange + self.timeout_s + self._line_s(len(frame) + 6 + 2 * reply_words)
                reply = self._await(sent, deadline)
                if reply is None:
                    last = DeviceTimeout(f"HV controller: no valid reply to {name} within {self.timeout_s:g} s")
                    continue
                if reply.kind == ACK:
                    return reply
                code = reply.nak_code
                self.counters.naks[code] = self.counters.naks.get(code, 0) + 1
                what = NAK_CODES.get(code, f"error {code}")
                if code in RETRY_NAKS:
                    last = DeviceFault(f"HV controller refused {name}: {what}")
                    time.sleep(0.01 if code == NAK_BUSY else 0)
                    continue
                if code == NAK_RANGE:
                    raise OutOfRange(f"HV controller refused {name}: {what}")
                raise NakError(code, f"HV controller refused {name}: {what}")
            assert last is not None
            raise type(last)(f"{last} (after {self.retries + 1} tries)")

    def _await(self, sent: set[int], deadline: float) -> Frame | None:
        """The first reply to any of `sent` before `deadline`; replies to other requests are discarded."""
        while True:
            frame = self._next_frame(deadline)
            if frame is None:
                return None
            self._owed.pop(frame.seq, None)
            if frame.seq in sent:
                return frame  # the other tries' replies stay owed, drained before the next request
            self.counters.stale_replies += 1

    # --- commands ----------------------------------------------------------------------
    def set_codes(self, codes: np.ndarray) -> np.ndarray:
        """Latch all codes; returns the codes the controller reports as latched."""
        codes = np.asarray(codes, np.int64)
        if codes.shape != (self.n,):
            raise OutOfRange(f"expected {self.n} codes, got shape {codes.shape}")
        latched = self._exchange(SET, self.n, codes, self.n).words()
        if latched.shape != codes.shape or not np.array_equal(latched, codes):
            raise DeviceFault("HV controller latched other codes than were sent")
        return latched

    def read_codes(self) -> np.ndarray:
        reply = self._exchange(READ, self.n, None, self.n)
        if reply.n != self.n:
            raise DeviceFault(f"HV controller reported {reply.n} channels, expected {self.n}")
        return reply.words()

    def status(self) -> ControllerStatus:
        w = self._exchange(STATUS, 1, None, 2).words()
        if len(w) == 0:
            raise DeviceFault("HV controller: STATUS reply without fault bits")
        return ControllerStatus(int(w[0]), int(w[1]) if len(w) > 1 else None)

    def version(self) -> ControllerVersion:
        """VERSION; a v1 controller (which NAKs it as an unknown command) gives `V1`."""
        try:
            w = self._exchange(VERSION, 0, None, 5).words()
        except NakError as e:
            if e.code == NAK_UNKNOWN:
                return V1
            raise
        if len(w) < 4:
            raise DeviceFault(f"HV controller: VERSION reply of {len(w)} words, expected 4")
        return ControllerVersion(int(w[0]) >> 8, int(w[0]) & 0xFF, int(w[1]), int(w[2]), int(w[3]))

    def set_table(self, table: int, values) -> np.ndarray:
        """Write one LIMITS table; returns what the controller holds after (its echo)."""
        values = np.asarray(values, np.int64)
        return self._exchange(LIMITS, 1 + len(values), np.concatenate([[table], values]), 1 + len(values)).words()

    def read_table(self, table: int, size: int) -> np.ndarray:
        return self._exchange(LIMITS, 1, [table], size).words()

    def set_watchdog(self, timeout_ms: int, ramp_interval_ms: int) -> np.ndarray:
        return self._exchange(WATCHDOG, 2, [timeout_ms, ramp_interval_ms], 2).words()

    def query_watchdog(self) -> np.ndarray:
        """(timeout ms, ramp interval ms) as the controller holds them; changes nothing."""
        return self._exchange(WATCHDOG, 0, None, 2).words()

    def heartbeat(self) -> None:
        self._exchange(HEARTBEAT, 0, None, 0)

    def arm(self, on: bool) -> bool:
        w = self._exchange(ARM, 1, [1 if on else 0], 1).words()
        return bool(w[0]) if len(w) else False

    def clear(self, mask: int) -> int:
        """Clear the sticky fault bits of `mask` whose cause is gone; returns the bits still set."""
        w = self._exchange(CLEAR, 1, [mask & 0xFFFF], 1).words()
        return int(w[0]) if len(w) else 0


class NakError(DeviceFault):
    """A NAK that is not retried; `code` is its error byte."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code
