"""The safety limits of config.toml [mirror.safety]: what any vector at the electrodes must keep (V).

Pure checks, no device: `violations` says why a vector is refused, `excess` how far beyond the
limits it lies, `narrowed` pulls them in by a DAC step for callers that saturate, `firmware` gives
them to a controller that enforces limits of its own.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .mirror import FirmwareLimits


class SafetyLimits(BaseModel):
    """Limits of config.toml [mirror.safety]; no caller can exceed them."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_v: float = Field(-300.0, description="lowest voltage of any electrode, V")
    max_v: float = Field(300.0, description="highest voltage of any electrode, V")
    max_neighbour_delta_v: float = Field(200.0, gt=0, description="largest difference between adjacent segments")
    max_step_v: float = Field(50.0, gt=0, description="largest change of any electrode in one write; larger ramps")
    step_interval_s: float = Field(0.005, ge=0, description="pause between ramp steps")
    safe_v: float = Field(0.0, description="the voltage of every electrode in the safe state")
    lease_s: float = Field(
        10.0,
        gt=0,
        le=3600,
        description="a controller's heartbeat keeps it armed this long after the control path last spoke "
        "(a write, a loop pass, a calibration step); then its watchdog ramps the mirror to safe",
    )

    @model_validator(mode="after")
    def _check(self) -> SafetyLimits:
        if not self.min_v < self.max_v:
            raise ValueError("min_v must be below max_v")
        if not self.min_v <= self.safe_v <= self.max_v:
            raise ValueError("safe_v must lie within [min_v, max_v]")
        return self

    def violations(self, volts: np.ndarray, neighbours: np.ndarray) -> str | None:
        """Why `volts` may not be applied (one line), or None."""
        v = np.asarray(volts, float)
        bad = ~np.isfinite(v)
        if bad.any():
            return f"electrode {int(np.flatnonzero(bad)[0])} is {v[bad][0]} (NaN/inf refused)"
        lo, hi = v < self.min_v - 1e-9, v > self.max_v + 1e-9
        if lo.any() or hi.any():
            i = int(np.flatnonzero(lo | hi)[0])
            return f"electrode {i} at {v[i]:.1f} V is outside [{self.min_v:g}, {self.max_v:g}] V"
        if len(neighbours):
            d = np.abs(v[neighbours[:, 0]] - v[neighbours[:, 1]])
            k = int(np.argmax(d))
            if d[k] > self.max_neighbour_delta_v + 1e-9:
                i, j = neighbours[k]
                return (
                    f"electrodes {i} and {j} differ by {d[k]:.1f} V, more than the "
                    f"{self.max_neighbour_delta_v:g} V neighbours may"
                )
        return None

    def excess(self, volts: np.ndarray, neighbours: np.ndarray) -> float:
        """How far (V) `volts` is beyond the absolute and neighbour limits at worst; 0 if allowed."""
        v = np.asarray(volts, float)
        if not np.all(np.isfinite(v)):
            return math.inf
        worst = max(float(np.max(v - self.max_v)), float(np.max(self.min_v - v)), 0.0)
        if len(neighbours):
            d = np.abs(v[neighbours[:, 0]] - v[neighbours[:, 1]])
            worst = max(worst, float(np.max(d)) - self.max_neighbour_delta_v)
        return worst

    def narrowed(self, margin_v: float) -> SafetyLimits:
        """These limits pulled in by margin_v (a DAC step): vectors within them stay within these after
        rounding to codes.  For callers that saturate (the loop's projection and constrained fit)."""
        if margin_v <= 0:
            return self
        return self.model_copy(
            update={
                "min_v": self.min_v + margin_v,
                "max_v": self.max_v - margin_v,
                "max_neighbour_delta_v": max(self.max_neighbour_delta_v - 2 * margin_v, margin_v),
            }
        )

    def firmware(self, neighbours: np.ndarray) -> FirmwareLimits:
        """These limits for a controller's own checks (MirrorDriver.install_limits)."""
        pairs = np.asarray(neighbours, int).reshape(-1, 2)
        return FirmwareLimits(
            self.min_v,
            self.max_v,
            self.max_neighbour_delta_v,
            self.max_step_v,
            self.safe_v,
            self.step_interval_s,
            tuple(map(tuple, pairs.tolist())),
        )
