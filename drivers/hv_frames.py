"""Frames of the bimorph HV controller protocol, version 2 (docs/hv_protocol.md).

Request:  A5 | cmd | seq | n | payload | CRC-16 (BE)   (payload size by command and n)
Reply:    5A | status | seq | n | payload | CRC-16 (BE) (ACK: n big-endian words; NAK: n = 1, one byte)
CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over every byte after the start byte.

The names and numbers here are shared by the host (drivers/hv_protocol.py) and the emulated
controller (sim/hv_firmware.py); `FrameScanner` is the one resynchronising parser both use.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

REQUEST_START, REPLY_START = 0xA5, 0x5A
HEADER = 4  # start, command/status, sequence, n
# commands; v1 controllers know SET, READ and STATUS only
SET, READ, STATUS, VERSION, LIMITS, WATCHDOG, HEARTBEAT, ARM, CLEAR = range(1, 10)
COMMAND_NAMES = {
    SET: "SET",
    READ: "READ",
    STATUS: "STATUS",
    VERSION: "VERSION",
    LIMITS: "LIMITS",
    WATCHDOG: "WATCHDOG",
    HEARTBEAT: "HEARTBEAT",
    ARM: "ARM",
    CLEAR: "CLEAR",
}
ACK, NAK = 0x06, 0x15
NAK_CODES = {
    1: "bad checksum",
    2: "bad length",
    3: "code out of range",
    4: "busy",
    5: "controller fault",
    6: "unknown command",
    7: "not armed",
    8: "step or neighbour limit",
    9: "not allowed while armed",
    10: "bad value",
}
NAK_CHECKSUM, NAK_LENGTH, NAK_RANGE, NAK_BUSY, NAK_FAULT, NAK_UNKNOWN = 1, 2, 3, 4, 5, 6
NAK_NOT_ARMED, NAK_LIMIT, NAK_ARMED, NAK_VALUE = 7, 8, 9, 10
RETRY_NAKS = frozenset({NAK_CHECKSUM, NAK_BUSY})  # the frame was not applied: sending it again is safe

# STATUS word 0: sticky fault bits (latched until CLEAR, and only while the cause is gone)
FAULT_BITS = {
    0: "over-temperature",
    1: "HV supply fault",
    2: "output current limit",
    3: "interlock open",
    4: "watchdog expired",
    5: "power-on reset",
}
EVENT_BITS = frozenset({4, 5})  # reports of what happened, cleared by the host at open; the rest refuse
FAULT_WATCHDOG, FAULT_POWER_ON = 1 << 4, 1 << 5
# STATUS word 1 (v2): state flags
FLAG_BITS = {0: "armed", 1: "ramping", 2: "watchdog enabled", 3: "limits set"}
FLAG_ARMED, FLAG_RAMPING, FLAG_WATCHDOG, FLAG_LIMITS = (1 << b for b in range(4))

# LIMITS tables (payload word 0)
TABLE_SCALARS, TABLE_LOW, TABLE_HIGH, TABLE_SAFE, TABLE_PAIRS = range(5)
TABLE_NAMES = {
    TABLE_SCALARS: "step/neighbour codes",
    TABLE_LOW: "low codes",
    TABLE_HIGH: "high codes",
    TABLE_SAFE: "safe codes",
    TABLE_PAIRS: "neighbour pairs",
}
# VERSION capabilities (word 1)
CAP_WATCHDOG, CAP_LIMITS, CAP_ARM = 1, 2, 4
PROTOCOL_VERSION = 0x0200  # major 2, minor 0
MAX_WORDS = 255


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def words(values) -> bytes:
    return np.asarray(values, dtype=">u2").tobytes()


def request_payload_size(cmd: int, n: int) -> int:
    """Bytes of payload a request of `cmd` with count `n` carries (READ and STATUS carry none)."""
    return 0 if cmd in (READ, STATUS) else 2 * n


def encode_request(cmd: int, seq: int, n: int, payload: bytes | np.ndarray | list | None = None) -> bytes:
    data = b"" if payload is None else payload if isinstance(payload, bytes) else words(payload)
    body = bytes([cmd, seq & 0xFF, n]) + data
    return bytes([REQUEST_START]) + body + struct.pack(">H", crc16(body))


def encode_reply(status: int, seq: int, payload: bytes, n: int) -> bytes:
    body = bytes([status, seq & 0xFF, n]) + payload
    return bytes([REPLY_START]) + body + struct.pack(">H", crc16(body))


def ack(seq: int, values) -> bytes:
    data = words(values)
    return encode_reply(ACK, seq, data, len(data) // 2)


def nak(seq: int, code: int) -> bytes:
    return encode_reply(NAK, seq, bytes([code]), 1)


@dataclass(frozen=True)
class Frame:
    """One frame with a valid CRC: `kind` is the command (request) or ACK/NAK (reply)."""

    kind: int
    seq: int
    n: int
    payload: bytes

    def words(self) -> np.ndarray:
        return np.frombuffer(self.payload, dtype=">u2").astype(np.int64)

    @property
    def nak_code(self) -> int:
        return self.payload[0] if self.payload else 0


class FrameScanner:
    """Frames out of a byte stream, resynchronising on garbage.

    The rule (both directions): look for the start byte; a header that cannot begin a frame,
    or a frame whose CRC fails, drops that start byte only and the scan goes on from the next
    byte, so a frame after the garbage is still found.  `partial()` says whether bytes of an
    unfinished frame are waiting (the reader's inter-byte timeout drops them with `drop()`).
    """

    def __init__(self, start: int, size_of, checksum_errors: list | None = None) -> None:
        self.start = start
        self._size_of = size_of  # (kind, n) -> payload bytes, or None if no frame has this header
        self.buffer = b""
        self.bad_checksums: list[tuple[int, int, int]] = [] if checksum_errors is None else checksum_errors

    def feed(self, data: bytes) -> list[Frame]:
        self.buffer += data
        out: list[Frame] = []
        while True:
            i = self.buffer.find(bytes([self.start]))
            if i < 0:
                self.buffer = b""
                return out
            self.buffer = self.buffer[i:]
            if len(self.buffer) < HEADER:
                return out
            kind, seq, n = self.buffer[1], self.buffer[2], self.buffer[3]
            size = self._size_of(kind, n)
            if size is None:
                self.buffer = self.buffer[1:]
                continue
            total = HEADER + size + 2
            if len(self.buffer) < total:
                return out
            frame = self.buffer[:total]
            body, crc = frame[1:-2], struct.unpack(">H", frame[-2:])[0]
            if crc16(body) != crc:
                self.bad_checksums.append((kind, seq, n))
                self.buffer = self.buffer[1:]
                continue
            self.buffer = self.buffer[total:]
            out.append(Frame(kind, seq, n, bytes(frame[HEADER:-2])))

    def partial(self) -> bool:
        return bool(self.buffer)

    def drop(self) -> list[Frame]:
        """Give up the unfinished frame at the head (its bytes stopped coming): skip its start byte;
        returns any whole frame found in the bytes after it."""
        rest, self.buffer = self.buffer[1:], b""
        return self.feed(rest)


def reply_size(status: int, n: int) -> int | None:
    if status == ACK:
        return 2 * n
    if status == NAK:
        return 1 if n == 1 else None
    return None


def reply_scanner() -> FrameScanner:
    return FrameScanner(REPLY_START, reply_size)


def request_scanner() -> FrameScanner:
    return FrameScanner(REQUEST_START, request_payload_size)


def frame_time_s(n_bytes: int, baudrate: int) -> float:
    """Seconds `n_bytes` take on a serial line at 8N1 (10 bits a byte)."""
    return 10.0 * n_bytes / baudrate
