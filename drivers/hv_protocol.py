"""The framed binary protocol of the bimorph high-voltage controller (docs/hv_protocol.md).

Request:  A5 | cmd | seq | n | n x uint16 DAC code (big endian, SET only) | CRC-16 (BE)
Reply:    5A | status | seq | n | payload | CRC-16 (BE)
CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over every byte after the start byte.
Commands: SET (0x01) latches all n codes at once and replies ACK with the latched codes;
READ (0x02) replies ACK with the held codes; STATUS (0x03) replies ACK with n = 1 and one
uint16 of fault bits (FAULT_BITS).  NAK replies carry n = 1 and one error
code.  The controller applies a SET only when the whole frame arrived with a valid CRC,
so a frame is never half-applied on the controller's side.

`HVProtocol` is the host side: it retries only where that is safe (SET is absolute and
idempotent; a frame the controller NAKed for its CRC or because it was busy was not
applied), and after a failure it reads back, so the caller always learns what the
controller holds, or that it cannot be known.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .errors import DeviceDisconnected, DeviceError, DeviceFault, DeviceTimeout, OutOfRange

REQUEST_START, REPLY_START = 0xA5, 0x5A
SET, READ, STATUS = 0x01, 0x02, 0x03
ACK, NAK = 0x06, 0x15
NAK_CODES = {
    1: "bad checksum",
    2: "bad length",
    3: "code out of range",
    4: "busy",
    5: "controller fault",
    6: "unknown command",
}
RETRY_NAKS = {1, 4}  # the frame was not applied: sending it again is safe
FAULT_BITS = {0: "over-temperature", 1: "HV supply fault", 2: "output current limit", 3: "interlock open"}
HEADER = 4
MAX_ELECTRODES = 255


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def _codes_payload(codes: np.ndarray) -> bytes:
    return np.asarray(codes, dtype=">u2").tobytes()


def encode_request(cmd: int, seq: int, n: int, codes: np.ndarray | None = None) -> bytes:
    body = bytes([cmd, seq & 0xFF, n]) + (b"" if codes is None else _codes_payload(codes))
    return bytes([REQUEST_START]) + body + struct.pack(">H", crc16(body))


def encode_reply(status: int, seq: int, payload: bytes, n: int) -> bytes:
    body = bytes([status, seq & 0xFF, n]) + payload
    return bytes([REPLY_START]) + body + struct.pack(">H", crc16(body))


@dataclass(frozen=True)
class Reply:
    status: int
    seq: int
    n: int
    payload: bytes

    def codes(self) -> np.ndarray:
        return np.frombuffer(self.payload, dtype=">u2").astype(np.int64)


class Transport(Protocol):
    """A byte link: serial port, USB bulk endpoints, or a test double."""

    def write(self, data: bytes) -> None: ...

    def read(self, n: int, timeout_s: float) -> bytes:
        """Up to n bytes; fewer only if timeout_s passed.  DeviceDisconnected if the link is gone."""
        ...

    def discard_input(self) -> None: ...

    def close(self) -> None: ...


class ChannelCalibration:
    """Per-channel DAC code <-> volts: volts = offset_v + code * volts_per_code."""

    def __init__(self, offset_v: np.ndarray, volts_per_code: np.ndarray, bits: int = 16) -> None:
        self.offset_v = np.asarray(offset_v, float)
        self.volts_per_code = np.asarray(volts_per_code, float)
        self.max_code = 2**bits - 1
        if self.offset_v.shape != self.volts_per_code.shape or np.any(self.volts_per_code == 0):
            raise ValueError("calibration needs one non-zero volts_per_code and one offset per channel")

    @classmethod
    def uniform(cls, n: int, min_v: float, max_v: float, bits: int = 16) -> ChannelCalibration:
        step = (max_v - min_v) / (2**bits - 1)
        return cls(np.full(n, min_v), np.full(n, step), bits)

    def to_codes(self, volts: np.ndarray) -> np.ndarray:
        codes = np.rint((np.asarray(volts, float) - self.offset_v) / self.volts_per_code).astype(np.int64)
        bad = (codes < 0) | (codes > self.max_code)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise OutOfRange(f"channel {i}: {volts[i]:.2f} V is outside the controller's DAC range")
        return codes

    def to_volts(self, codes: np.ndarray) -> np.ndarray:
        return self.offset_v + np.asarray(codes, float) * self.volts_per_code


class HVProtocol:
    """Host side of the protocol on one transport."""

    def __init__(self, transport: Transport, n: int, timeout_s: float = 0.2, retries: int = 2) -> None:
        if not 1 <= n <= MAX_ELECTRODES:
            raise ValueError(f"the protocol carries 1..{MAX_ELECTRODES} channels, got {n}")
        self.transport, self.n = transport, n
        self.timeout_s, self.retries = timeout_s, retries
        self._seq = 0

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFF
        return self._seq

    def _read_exact(self, n: int, deadline: float) -> bytes:
        data = b""
        while len(data) < n:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            data += self.transport.read(n - len(data), left)
        if len(data) < n:
            raise DeviceTimeout(f"HV controller: reply incomplete ({len(data)} of {n} bytes) after {self.timeout_s} s")
        return data

    def _read_reply(self, seq: int) -> Reply:
        deadline = time.monotonic() + self.timeout_s
        start = self._read_exact(1, deadline)
        if start[0] != REPLY_START:
            raise DeviceFault(f"HV controller: garbled reply (start byte 0x{start[0]:02X})")
        head = self._read_exact(3, deadline)
        status, rseq, n = head
        size = 1 if status == NAK else 2 * n
        if status not in (ACK, NAK) or (status == ACK and n not in (self.n, 1)):
            raise DeviceFault(f"HV controller: garbled reply (status 0x{status:02X}, n {n})")
        rest = self._read_exact(size + 2, deadline)
        payload, crc = rest[:-2], struct.unpack(">H", rest[-2:])[0]
        if crc16(head + payload) != crc:
            raise DeviceFault("HV controller: reply checksum mismatch")
        if rseq != seq:
            raise DeviceFault(f"HV controller: reply to request {rseq}, expected {seq}")
        return Reply(status, rseq, n, payload)

    def _exchange(self, cmd: int, codes: np.ndarray | None = None) -> Reply:
        """One request with bounded retries of the failures after which a resend is safe."""
        last: DeviceError | None = None
        for _ in range(self.retries + 1):
            seq = self._next_seq()
            self.transport.discard_input()  # a late reply to an earlier try must not be read as this one's
            self.transport.write(encode_request(cmd, seq, self.n if cmd != STATUS else 1, codes))
            try:
                reply = self._read_reply(seq)
            except DeviceDisconnected:
                raise
            except (DeviceTimeout, DeviceFault) as e:
                last = e
                continue
            if reply.status == ACK:
                return reply
            code = reply.payload[0] if reply.payload else 0
            what = NAK_CODES.get(code, f"error {code}")
            if code in RETRY_NAKS:
                last = DeviceFault(f"HV controller refused the frame: {what}")
                time.sleep(0.01 if code == 4 else 0)
                continue
            if code == 3:
                raise OutOfRange(f"HV controller refused the codes: {what}")
            raise DeviceFault(f"HV controller refused the frame: {what}")
        assert last is not None
        raise type(last)(f"{last} (after {self.retries + 1} tries)")

    def set_codes(self, codes: np.ndarray) -> np.ndarray:
        """Latch all codes; returns the codes the controller reports as latched."""
        codes = np.asarray(codes, np.int64)
        if codes.shape != (self.n,):
            raise OutOfRange(f"expected {self.n} codes, got shape {codes.shape}")
        reply = self._exchange(SET, codes)
        latched = reply.codes()
        if latched.shape != codes.shape or not np.array_equal(latched, codes):
            raise DeviceFault("HV controller latched other codes than were sent")
        return latched

    def read_codes(self) -> np.ndarray:
        reply = self._exchange(READ)
        if reply.n != self.n:
            raise DeviceFault(f"HV controller reported {reply.n} channels, expected {self.n}")
        return reply.codes()

    def status_bits(self) -> list[str]:
        """Faults the controller reports (empty when healthy)."""
        reply = self._exchange(STATUS)
        bits = int.from_bytes(reply.payload[:2], "big") if reply.payload else 0
        return [name for bit, name in FAULT_BITS.items() if bits >> bit & 1]
