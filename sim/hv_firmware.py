"""The firmware of an emulated bimorph HV controller: protocol v2 of docs/hv_protocol.md (or v1).

`HVFirmware` is the controller's logic without a link: `handle(frame, now)` answers one
request, `tick(now)` runs its clock (the watchdog and its own ramps).  It keeps every vector
its outputs take (`outputs`, codes with their times) so that tests and the safety campaign
can check what really reached the electrodes, whoever sent it.  It can be told to misbehave
for the next requests (`misbehave`).

What it does, as a careful firmware would: frames apply whole or not at all; a SET is
refused (NAK) unless armed, inside every channel's code window, within the step limit of
the outputs now and within the neighbour limit of the installed pairs; a fault disarms and
ramps to the safe codes at the firmware's own pace; the watchdog does the same when no
valid frame came for its timeout.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Literal

import numpy as np

from drivers.hv_frames import (
    ARM,
    CAP_ARM,
    CAP_LIMITS,
    CAP_WATCHDOG,
    CLEAR,
    EVENT_BITS,
    FAULT_POWER_ON,
    FAULT_WATCHDOG,
    FLAG_ARMED,
    FLAG_LIMITS,
    FLAG_RAMPING,
    FLAG_WATCHDOG,
    HEARTBEAT,
    LIMITS,
    NAK_ARMED,
    NAK_BUSY,
    NAK_CHECKSUM,
    NAK_FAULT,
    NAK_LENGTH,
    NAK_LIMIT,
    NAK_NOT_ARMED,
    NAK_RANGE,
    NAK_UNKNOWN,
    NAK_VALUE,
    PROTOCOL_VERSION,
    READ,
    SET,
    STATUS,
    TABLE_HIGH,
    TABLE_LOW,
    TABLE_PAIRS,
    TABLE_SAFE,
    TABLE_SCALARS,
    VERSION,
    WATCHDOG,
    Frame,
    ack,
    nak,
)

Misbehaviour = Literal[
    "no_reply",
    "nak_checksum",
    "nak_busy",
    "nak_fault",
    "garbled",
    "short",
    "apply_silently",
    "disconnect",
    "bad_echo",
    "wrong_seq",
    "duplicate",
    "late",
]
EVENT_MASK = sum(1 << b for b in EVENT_BITS)


class HVFirmware:
    """The controller's state and protocol logic; times are time.monotonic() seconds."""

    def __init__(
        self,
        n: int,
        bits: int = 16,
        fault_bits: int = 0,
        version: int = 2,
        max_reply_ms: int = 300,
        now: float = 0.0,
    ) -> None:
        if version not in (1, 2):
            raise ValueError("the emulator speaks protocol version 1 or 2")
        self.n, self.max_code, self.version = n, 2**bits - 1, version
        self.max_reply_ms = max_reply_ms
        mid = (self.max_code + 1) // 2
        self.codes = np.full(n, mid, dtype=np.int64)  # power-up: the factory safe codes
        self.low = np.zeros(n, np.int64)
        self.high = np.full(n, self.max_code, np.int64)
        self.safe = np.full(n, mid, np.int64)
        self.max_step, self.max_neighbour = self.max_code, self.max_code
        self.pairs = np.zeros((0, 2), np.int64)
        self.tables_set: set[int] = set()
        self.armed = version == 1  # a v1 controller has no arming: it always drives its outputs
        self.faults = fault_bits | (FAULT_POWER_ON if version == 2 else 0)
        self.causes = fault_bits  # fault conditions still present (CLEAR cannot clear those)
        self.watchdog_ms, self.ramp_interval_ms = 0, 10
        self.last_valid = now
        self.watchdog_fired_at: float | None = None
        self.watchdog_last_frame_at: float | None = None  # the last valid frame before it fired
        self._ramp: tuple[np.ndarray, np.ndarray, int, int] | None = None  # start, target, step k, of K
        self._next_ramp = 0.0
        self.outputs: list[tuple[float, np.ndarray]] = [(now, self.codes.copy())]
        self.frames_applied = 0
        self.requests = 0
        self.log: list[tuple[int, str]] = []  # (command, outcome)
        self._plan: list[Misbehaviour] = []
        self.lock = threading.RLock()
        self.disconnected = False  # set by the "disconnect" misbehaviour: the link must drop
        self.on_apply: Callable[[np.ndarray], None] | None = None
        self.on_request: Callable[[int], None] | None = None  # called with the count as each request is handled
        self.resets: list[float] = []  # times of power_cycle()

    # --- test controls ------------------------------------------------------------------
    def misbehave(self, mode: Misbehaviour, times: int = 1) -> None:
        """Misbehave in `mode` for the next `times` requests."""
        with self.lock:
            self._plan += [mode] * times

    def behave(self) -> None:
        """Drop the misbehaviours still planned."""
        with self.lock:
            self._plan.clear()

    def raise_fault(self, bit: int, now: float, persists: bool = True) -> None:
        """A fault condition appears (over-temperature, interlock...): latch it, disarm, ramp to safe."""
        with self.lock:
            self.faults |= 1 << bit
            if persists:
                self.causes |= 1 << bit
            self._disarm(now)

    def power_cycle(self, now: float) -> None:
        """The controller loses power and comes back: the outputs discharge to the factory safe codes at
        once (no ramp: the HV stage is off), the power-up tables, disarmed, watchdog off, fault bit 5."""
        with self.lock:
            mid = (self.max_code + 1) // 2
            self.low, self.high = np.zeros(self.n, np.int64), np.full(self.n, self.max_code, np.int64)
            self.safe = np.full(self.n, mid, np.int64)
            self.max_step = self.max_neighbour = self.max_code
            self.pairs = np.zeros((0, 2), np.int64)
            self.tables_set = set()
            self.armed = self.version == 1
            self.faults = self.causes | (FAULT_POWER_ON if self.version == 2 else 0)
            self.watchdog_ms, self.ramp_interval_ms = 0, 10
            self._ramp = None
            self.resets.append(now)
            self._output(np.full(self.n, mid, np.int64), now)

    def end_cause(self, bit: int) -> None:
        with self.lock:
            self.causes &= ~(1 << bit)

    @property
    def ramping(self) -> bool:
        """The firmware is ramping to its safe codes on its own."""
        return self._ramp is not None

    def volts(self, min_v: float = -300.0, max_v: float = 300.0) -> np.ndarray:
        return min_v + self.codes * (max_v - min_v) / self.max_code

    # --- clock --------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """The watchdog, and a step of the firmware's own ramp when one is due."""
        with self.lock:
            if self.armed and self.watchdog_ms and now - self.last_valid > self.watchdog_ms / 1000:
                self.faults |= FAULT_WATCHDOG
                self.watchdog_fired_at, self.watchdog_last_frame_at = now, self.last_valid
                self._disarm(now)
            while self._ramp is not None and now >= self._next_ramp:
                start, target, k, total = self._ramp
                k += 1
                self._output(np.rint(start + (target - start) * (k / total)).astype(np.int64), self._next_ramp)
                self._ramp = None if k >= total else (start, target, k, total)
                self._next_ramp += self.ramp_interval_ms / 1000

    def next_event(self) -> float | None:
        """When tick() next has something to do (None: nothing scheduled)."""
        with self.lock:
            times = []
            if self._ramp is not None:
                times.append(self._next_ramp)
            if self.armed and self.watchdog_ms:
                times.append(self.last_valid + self.watchdog_ms / 1000 + 1e-4)
            return min(times) if times else None

    def _output(self, codes: np.ndarray, now: float) -> None:
        self.codes = codes
        self.outputs.append((now, codes.copy()))

    def _disarm(self, now: float) -> None:
        """HV off after a ramp to the safe codes, in steps of at most max_step."""
        self.armed = False
        d = float(np.max(np.abs(self.safe - self.codes)))
        if d > 0 and self._ramp is None:
            total = max(1, int(np.ceil(d / self.max_step)))
            self._ramp = (self.codes.astype(float), self.safe.astype(float), 0, total)
            self._next_ramp = now + self.ramp_interval_ms / 1000

    # --- protocol -----------------------------------------------------------------------
    def plan_next(self) -> Misbehaviour | None:
        with self.lock:
            return self._plan.pop(0) if self._plan else None

    def bad_checksum(self, seq: int) -> bytes:
        """The reply to a request whose header was read but whose CRC failed."""
        self.requests += 1
        self.log.append((0, "nak 1"))
        return nak(seq, NAK_CHECKSUM)

    def handle(self, frame: Frame, now: float, mode: Misbehaviour | None = None) -> bytes:
        """Answer one request with a valid CRC (any misbehaviour applied by the caller's link)."""
        with self.lock:
            self.requests += 1
            if self.on_request is not None:
                self.on_request(self.requests)
            self.tick(now)
            self.last_valid = now
            if mode in ("nak_checksum", "nak_busy", "nak_fault"):
                code = {"nak_checksum": NAK_CHECKSUM, "nak_busy": NAK_BUSY, "nak_fault": NAK_FAULT}[mode]
                self.log.append((frame.kind, f"nak {code}"))
                return nak(frame.seq, code)
            return self._answer(frame, now, mode)

    def _answer(self, f: Frame, now: float, mode: Misbehaviour | None) -> bytes:
        cmd, seq, w = f.kind, f.seq, f.words()
        v2 = self.version == 2
        if cmd == STATUS:
            return self._ok(cmd, seq, [self.faults, self._flags()] if v2 else [self.faults])
        if cmd == READ:
            if f.n != self.n:
                return self._refuse(cmd, seq, NAK_LENGTH)
            return self._ok(cmd, seq, self.codes)
        if cmd == SET:
            return self._set(seq, f, w, now, mode)
        if not v2:
            return self._refuse(cmd, seq, NAK_UNKNOWN)
        if cmd == VERSION:
            caps = CAP_WATCHDOG | CAP_LIMITS | CAP_ARM
            return self._ok(cmd, seq, [PROTOCOL_VERSION, caps, self.n, self.max_reply_ms])
        if cmd == HEARTBEAT:
            return self._ok(cmd, seq, [])
        if cmd == WATCHDOG:
            if len(w) == 2:
                if w[1] < 1:
                    return self._refuse(cmd, seq, NAK_VALUE)
                self.watchdog_ms, self.ramp_interval_ms = int(w[0]), int(w[1])
            elif len(w):
                return self._refuse(cmd, seq, NAK_LENGTH)
            return self._ok(cmd, seq, [self.watchdog_ms, self.ramp_interval_ms])
        if cmd == ARM:
            if len(w) != 1:
                return self._refuse(cmd, seq, NAK_LENGTH)
            if w[0]:
                if self.faults:
                    return self._refuse(cmd, seq, NAK_FAULT)
                if self._ramp is None:  # a firmware ramp to safe runs to its end first
                    self.armed = True
            else:
                self._disarm(now)
            return self._ok(cmd, seq, [int(self.armed)])
        if cmd == CLEAR:
            if len(w) != 1:
                return self._refuse(cmd, seq, NAK_LENGTH)
            self.faults &= ~(int(w[0]) & ~self.causes)
            return self._ok(cmd, seq, [self.faults])
        if cmd == LIMITS:
            return self._limits(seq, w)
        return self._refuse(cmd, seq, NAK_UNKNOWN)

    def _flags(self) -> int:
        return (
            (FLAG_ARMED if self.armed else 0)
            | (FLAG_RAMPING if self._ramp is not None else 0)
            | (FLAG_WATCHDOG if self.watchdog_ms else 0)
            | (FLAG_LIMITS if len(self.tables_set) == 5 else 0)
        )

    def _ok(self, cmd: int, seq: int, values) -> bytes:
        self.log.append((cmd, "ok"))
        return ack(seq, values)

    def _refuse(self, cmd: int, seq: int, code: int) -> bytes:
        self.log.append((cmd, f"nak {code}"))
        return nak(seq, code)

    def _set(self, seq: int, f: Frame, codes: np.ndarray, now: float, mode) -> bytes:
        if f.n != self.n:
            return self._refuse(SET, seq, NAK_LENGTH)
        if np.any(codes > self.max_code) or np.any(codes < self.low) or np.any(codes > self.high):
            return self._refuse(SET, seq, NAK_RANGE)
        if self.version == 2:
            if self.faults & ~EVENT_MASK:
                return self._refuse(SET, seq, NAK_FAULT)
            if not self.armed:
                return self._refuse(SET, seq, NAK_NOT_ARMED)
            if np.max(np.abs(codes - self.codes)) > self.max_step:
                return self._refuse(SET, seq, NAK_LIMIT)
            i, j = self.pairs[:, 0], self.pairs[:, 1]
            if len(self.pairs) and np.max(np.abs(codes[i] - codes[j])) > self.max_neighbour:
                return self._refuse(SET, seq, NAK_LIMIT)
        self._output(codes.copy(), now)  # the whole frame at once
        self.frames_applied += 1
        if self.on_apply is not None:
            self.on_apply(codes)
        echo = codes.copy()
        if mode == "bad_echo":
            echo[0] ^= 1
        return self._ok(SET, seq, echo)

    def _limits(self, seq: int, w: np.ndarray) -> bytes:
        if len(w) == 0:
            return self._refuse(LIMITS, seq, NAK_LENGTH)
        table, values = int(w[0]), w[1:]
        if table not in (TABLE_SCALARS, TABLE_LOW, TABLE_HIGH, TABLE_SAFE, TABLE_PAIRS):
            return self._refuse(LIMITS, seq, NAK_VALUE)
        if len(values):
            if self.armed:
                return self._refuse(LIMITS, seq, NAK_ARMED)
            code = self._install(table, values)
            if code:
                return self._refuse(LIMITS, seq, code)
            self.tables_set.add(table)
        return self._ok(LIMITS, seq, [table, *self._table(table)])

    def _table(self, table: int) -> np.ndarray:
        if table == TABLE_SCALARS:
            return np.array([self.max_step, self.max_neighbour])
        if table == TABLE_PAIRS:
            return self.pairs[:, 0] << 8 | self.pairs[:, 1]
        return {TABLE_LOW: self.low, TABLE_HIGH: self.high, TABLE_SAFE: self.safe}[table]

    def _install(self, table: int, v: np.ndarray) -> int:
        """Install a table; a NAK code if it is refused (0 if installed)."""
        if table == TABLE_SCALARS:
            if len(v) != 2:
                return NAK_LENGTH
            if v[0] < 1 or v[1] < 1:
                return NAK_VALUE
            self.max_step, self.max_neighbour = int(v[0]), int(v[1])
        elif table == TABLE_PAIRS:
            pairs = np.stack([v >> 8, v & 0xFF], axis=1)
            if np.any(pairs >= self.n) or np.any(pairs[:, 0] == pairs[:, 1]):
                return NAK_VALUE
            self.pairs = pairs
        else:
            if len(v) != self.n:
                return NAK_LENGTH
            low = v if table == TABLE_LOW else self.low
            high = v if table == TABLE_HIGH else self.high
            safe = v if table == TABLE_SAFE else self.safe
            if table != TABLE_SAFE and np.any(low > high):
                return NAK_VALUE
            if table == TABLE_SAFE and (np.any(safe < low) or np.any(safe > high)):
                return NAK_VALUE
            setattr(self, {TABLE_LOW: "low", TABLE_HIGH: "high", TABLE_SAFE: "safe"}[table], v.copy())
        return 0
