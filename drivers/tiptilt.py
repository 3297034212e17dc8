"""A tip/tilt mount (a steering mirror on two piezo or stepper axes) in the common path: its interface.

Where a lab has one, the loop hands it the beam's tip and tilt (aoctl/control/tiptilt.py), so that a
bimorph with little tilt stroke of its own is spared it and the focal spot stays put.  Positions are
the mount's own units on each axis, microradians of mechanical tilt by convention; what a unit does to
the wavefront is measured through the WFS, never assumed.  A mount refuses a position outside its
limits: nothing is applied, as a mirror's safety layer refuses out-of-range volts.
"""

from __future__ import annotations

import math
from abc import abstractmethod
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .base import Device
from .errors import OutOfRange


class TipTiltLimits(BaseModel):
    """[tiptilt.limits]: the range the mount may be driven over, in its units (urad by convention)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    x_urad: tuple[float, float] = Field((-1000.0, 1000.0), description="least and greatest x position, urad")
    y_urad: tuple[float, float] = Field((-1000.0, 1000.0), description="least and greatest y position, urad")

    def refusal(self, position: np.ndarray) -> str | None:
        """Why `position` (x, y) is outside the limits, or None."""
        p = np.asarray(position, float)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            return f"a tip/tilt position is two finite numbers (x, y), not {p.tolist()}"
        for axis, value, (lo, hi) in (("x", p[0], self.x_urad), ("y", p[1], self.y_urad)):
            if not lo <= value <= hi:
                return f"tip/tilt {axis} {value:.1f} urad is outside its limits [{lo:g}, {hi:g}]"
        return None

    def clip(self, position: np.ndarray) -> np.ndarray:
        """The nearest position within the limits (the box's projection)."""
        p = np.asarray(position, float)
        return np.array([np.clip(p[0], *self.x_urad), np.clip(p[1], *self.y_urad)])

    @property
    def centre(self) -> np.ndarray:
        return np.array([sum(self.x_urad) / 2, sum(self.y_urad) / 2])


class TipTiltMount(Device):
    """A two-axis mount: `move_to` within its limits, `position` the last position it reached."""

    simulated = False

    def __init__(self, limits: TipTiltLimits | None = None) -> None:
        super().__init__()
        self.limits = limits or TipTiltLimits()
        self.moves = 0
        self.last_position: np.ndarray | None = None  # where it was last driven (urad), known without asking it

    def move_to(self, position: np.ndarray) -> None:
        """Drive to `position` (x, y) in urad; OutOfRange, with nothing applied, outside the limits."""
        self._check_open()
        why = self.limits.refusal(position)
        if why is not None:
            raise OutOfRange(why)
        target = np.asarray(position, float)
        self._move(target)
        self.last_position = target.copy()
        self.moves += 1

    @abstractmethod
    def _move(self, position: np.ndarray) -> None:
        """Drive the hardware to `position` (x, y) urad, within the limits; return once it is there."""

    @abstractmethod
    def position(self) -> np.ndarray:
        """(x, y) urad where the mount is, as the hardware reports it."""

    def status(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "open": self.is_open,
            "simulated": self.simulated,
            "limits_urad": {"x": list(self.limits.x_urad), "y": list(self.limits.y_urad)},
            "moves": self.moves,
        }
        if self.is_open:
            p = self.position()
            out["position_urad"] = [float(p[0]), float(p[1])] if np.all(np.isfinite(p)) else None
        return out


def reach(limits: TipTiltLimits, position: np.ndarray, direction: np.ndarray) -> float:
    """How far (in units of `direction`, urad per unit) the mount can go from `position` along `direction`
    and stay within `limits`: inf for a zero direction."""
    p, d = np.asarray(position, float), np.asarray(direction, float)
    out = math.inf
    for value, step, (lo, hi) in ((p[0], d[0], limits.x_urad), (p[1], d[1], limits.y_urad)):
        if step > 0:
            out = min(out, (hi - value) / step)
        elif step < 0:
            out = min(out, (lo - value) / step)
    return max(out, 0.0)
