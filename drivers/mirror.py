"""The deformable-mirror interface: a bimorph behind its high-voltage controller.

Drivers implement `MirrorDriver` (write a full voltage vector, read it back); nobody
above the drivers calls them directly: `drivers.safety.SafeMirror` wraps every driver,
and `drivers.channels.MirrorChannels` composes the command from named channels.
"""

from __future__ import annotations

import math
from abc import abstractmethod
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .base import Device
from .heartbeat import Lease


class Ring(BaseModel):
    """A ring of equal segmented electrodes between two radii (mm), the first starting at angle0_deg."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    inner_mm: float = Field(ge=0)
    outer_mm: float = Field(gt=0)
    count: int = Field(ge=1, le=256)
    angle0_deg: float = 0.0


class ElectrodeLayout(BaseModel):
    """Electrodes of a bimorph: rings of segments on the outer piezo disc, plus optional solid ones.

    Electrode i < n_segmented is a segment (ring by ring, counter-clockwise from angle0);
    the solid electrodes (the inner disc's curvature electrode) come last.  Units: mm.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mirror_diameter_mm: float = Field(120.0, gt=0, description="the plate's diameter, mm")
    aperture_diameter_mm: float = Field(100.0, gt=0, description="the beam's diameter on the mirror, mm")
    # 6 + 10 + 14 segments over the 100 mm aperture and 18 on the rim beyond it: of the
    # 48-segment layouts we compared on the Poisson plate model, this one fits Noll 4-25 best
    # (docs/decisions.md, "The electrode layout")
    rings: tuple[Ring, ...] = Field(
        (
            Ring(inner_mm=0, outer_mm=22, count=6),
            Ring(inner_mm=22, outer_mm=37, count=10, angle0_deg=18),
            Ring(inner_mm=37, outer_mm=50, count=14),
            Ring(inner_mm=50, outer_mm=60, count=18, angle0_deg=10),
        ),
        description="rings of segments from the centre out (radii in mm, first segment's angle in degrees)",
    )
    solid: int = Field(1, ge=0, le=4, description="solid electrodes (whole-disc curvature)")

    @model_validator(mode="after")
    def _check(self) -> ElectrodeLayout:
        if self.aperture_diameter_mm > self.mirror_diameter_mm:
            raise ValueError("the aperture cannot be larger than the mirror")
        for a, b in zip(self.rings, self.rings[1:], strict=False):
            if not math.isclose(a.outer_mm, b.inner_mm) and b.inner_mm < a.outer_mm:
                raise ValueError(f"rings overlap at {b.inner_mm} mm")
        if any(r.outer_mm <= r.inner_mm for r in self.rings):
            raise ValueError("each ring needs outer_mm > inner_mm")
        if self.rings and self.rings[-1].outer_mm > self.mirror_diameter_mm / 2 + 1e-9:
            raise ValueError("the outer ring extends beyond the mirror")
        return self

    @property
    def n_segmented(self) -> int:
        return sum(r.count for r in self.rings)

    @property
    def n_electrodes(self) -> int:
        return self.n_segmented + self.solid

    def segments(self) -> list[tuple[float, float, float, float]]:
        """(inner_mm, outer_mm, angle_start_rad, angle_end_rad) of each segment."""
        out = []
        for r in self.rings:
            step = 2 * math.pi / r.count
            a0 = math.radians(r.angle0_deg)
            out += [(r.inner_mm, r.outer_mm, a0 + i * step, a0 + (i + 1) * step) for i in range(r.count)]
        return out

    @cached_property
    def neighbours(self) -> tuple[tuple[int, int], ...]:
        """Pairs (i, j), i < j, of segments that share an edge (same ring side by side, or across a ring border)."""
        segs = self.segments()
        pairs = set()
        for i, (ri, ro, a0, a1) in enumerate(segs):
            for j in range(i + 1, len(segs)):
                rj, roj, b0, b1 = segs[j]
                if math.isclose(ri, rj) and math.isclose(ro, roj):  # same ring: adjacent angles
                    if _angles_touch(a0, a1, b0, b1):
                        pairs.add((i, j))
                elif (math.isclose(ro, rj) or math.isclose(roj, ri)) and min(ro, roj) > 0:
                    if _angular_overlap(a0, a1, b0, b1) > 1e-9:
                        pairs.add((i, j))
        return tuple(sorted(pairs))

    def electrode_map(self, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
        """Index of the segment under each point (-1 outside every segment)."""
        r = np.hypot(x_mm, y_mm)
        theta = np.arctan2(y_mm, x_mm)
        out = np.full(r.shape, -1, dtype=int)
        for i, (ri, ro, a0, a1) in enumerate(self.segments()):
            rel = np.mod(theta - a0, 2 * np.pi)
            inside = (r >= ri) & (r < ro) & (rel < (a1 - a0))
            out[inside] = i
        return out


def _angles_touch(a0: float, a1: float, b0: float, b1: float) -> bool:
    two_pi = 2 * math.pi
    return any(math.isclose(math.remainder(x - y, two_pi), 0.0, abs_tol=1e-9) for x, y in ((a1, b0), (b1, a0)))


def _angular_overlap(a0: float, a1: float, b0: float, b1: float) -> float:
    """Length (rad) of the overlap of two arcs on the circle."""
    total = 0.0
    for shift in (-2 * math.pi, 0.0, 2 * math.pi):
        total += max(0.0, min(a1, b1 + shift) - max(a0, b0 + shift))
    return total


@dataclass(frozen=True)
class FirmwareLimits:
    """The safety limits in volts, for a controller that enforces limits of its own (set at open)."""

    min_v: float
    max_v: float
    max_neighbour_delta_v: float
    max_step_v: float
    safe_v: float
    step_interval_s: float
    pairs: tuple[tuple[int, int], ...]


class MirrorDriver(Device):
    """A mirror's high-voltage controller: whole-vector writes, in volts, one value per electrode.

    A driver whose controller rounds to DAC codes says so in `quantize` (the safety layer checks
    the vector the outputs will really hold); one whose controller has limits, a watchdog or an
    arming step of its own takes the safety limits in `install_limits` before it is opened.
    """

    layout: ElectrodeLayout
    voltage_range: tuple[float, float]
    resolution_v: float = 0.0  # the largest step one DAC code makes on any channel (0: continuous)
    settle_s: float = 0.0  # after a confirmed write, the surface has settled this much later (s); frames
    # exposed before then are discarded where a frame must show the new shape (aoctl.control.settle)
    simulated: bool = False
    lease: Lease | None = None  # set by the safety layer: a controller with a heartbeat beats only while it runs

    @property
    def n_electrodes(self) -> int:
        return self.layout.n_electrodes

    def quantize(self, volts: np.ndarray) -> np.ndarray:
        """The voltages the outputs will hold for this command (V)."""
        return np.asarray(volts, float)

    def install_limits(self, limits: FirmwareLimits) -> None:
        """Take the safety limits for the controller's own checks (called before open)."""

    def safety_report(self) -> dict[str, Any]:
        """What the controller itself guards: its watchdog, its own limits, whether it is armed."""
        return {"watchdog_s": None, "firmware_limits": False, "armed": None}

    @abstractmethod
    def write(self, volts: np.ndarray) -> None:
        """Set every electrode; returns once the controller confirmed the whole vector."""

    @abstractmethod
    def read_back(self) -> np.ndarray:
        """The voltages the controller holds now (V)."""

    def status(self) -> dict[str, Any]:
        return {"open": self.is_open, "electrodes": self.n_electrodes, "voltage_range": list(self.voltage_range)}
