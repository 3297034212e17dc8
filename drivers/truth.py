"""What a simulated bench knows and a lab does not: the truth behind the devices.

A simulator (ours in sim/, or a lab's own driver package) may offer it beside its mirror and
cameras; the calibration then records the true Strehl ratio and the mirror's fitting limit
next to its estimates.  Nothing is read through the device drivers, and on hardware there is
no truth: results carry None.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np

    from .safety_limits import SafetyLimits


@runtime_checkable
class BenchTruth(Protocol):
    def true_strehl(self) -> float:
        """The Strehl ratio of the focus path now: its focal spot's peak, wherever it lands, against the
        unaberrated peak (what a focal camera's peak measures)."""
        ...

    def fitting_limit_strehl(
        self, limits: SafetyLimits | None, neighbours: np.ndarray | None, *, hold_pointing: bool
    ) -> float:
        """The best Strehl ratio of a least-squares mirror fit to the focus path: within `limits` (for
        the electrode pairs `neighbours`) or unlimited (None); the focal spot held where it is
        (`hold_pointing`, as [calibration] hold_pointing holds it) or free to move.  Keyword-only: a
        simulator written for the older `free_pointing` (the opposite sense) fails loudly, not silently."""
        ...
