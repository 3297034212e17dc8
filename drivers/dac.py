"""DAC codes <-> volts, per channel, for controllers that latch integer codes."""

from __future__ import annotations

import numpy as np

from .errors import OutOfRange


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

    @property
    def lsb_v(self) -> float:
        """The largest volts one code step makes on any channel."""
        return float(np.max(np.abs(self.volts_per_code)))

    def to_codes(self, volts: np.ndarray) -> np.ndarray:
        """The nearest code per channel; OutOfRange if a voltage is beyond a channel's DAC."""
        v = np.asarray(volts, float)
        if not np.all(np.isfinite(v)):
            raise OutOfRange("non-finite voltage refused before the DAC")
        codes = np.rint((v - self.offset_v) / self.volts_per_code).astype(np.int64)
        bad = (codes < 0) | (codes > self.max_code)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise OutOfRange(f"channel {i}: {v[i]:.2f} V is outside the controller's DAC range")
        return codes

    def to_volts(self, codes: np.ndarray) -> np.ndarray:
        return self.offset_v + np.asarray(codes, float) * self.volts_per_code

    def code_window(self, min_v: float, max_v: float) -> tuple[np.ndarray, np.ndarray]:
        """Per channel, the lowest and highest code whose output lies within [min_v, max_v]."""
        a = (min_v - self.offset_v) / self.volts_per_code
        b = (max_v - self.offset_v) / self.volts_per_code
        low = np.clip(np.ceil(np.minimum(a, b) - 1e-9), 0, self.max_code).astype(np.int64)
        high = np.clip(np.floor(np.maximum(a, b) + 1e-9), 0, self.max_code).astype(np.int64)
        return low, high

    def neighbour_codes(self, min_v: float, max_v: float, max_delta_v: float, pairs: np.ndarray) -> int:
        """The largest code difference of any pair whose outputs lie within [min_v, max_v] and differ
        by at most max_delta_v: the firmware's neighbour limit that refuses no allowed vector."""
        if not len(pairs):
            return self.max_code
        best = 0.0
        for i, j in np.asarray(pairs, int).reshape(-1, 2):
            # |c_i - c_j| is linear in (v_i, v_j) on a convex polygon: its maximum is at a vertex
            points = [(x, y) for x in (min_v, max_v) for y in (min_v, max_v)]
            for d in (-max_delta_v, max_delta_v):
                for edge in (min_v, max_v):
                    points += [(edge, edge - d), (edge + d, edge)]
            tol = 1e-9
            for x, y in points:
                inside = min_v - tol <= min(x, y) and max(x, y) <= max_v + tol
                if inside and abs(x - y) <= max_delta_v + tol:
                    ci = (x - self.offset_v[i]) / self.volts_per_code[i]
                    cj = (y - self.offset_v[j]) / self.volts_per_code[j]
                    best = max(best, abs(ci - cj))
        return int(np.floor(best + 1e-6))
