"""The mirror modes the sensors do not see, and the volts that stand on them.

The loop's SVD drops the mirror modes its interaction matrix cannot tell from noise
(control_matrix.truncated_pinv): patterns of electrodes whose optical effect the WFS does not
see, such as a plate's null patterns or electrodes beyond the beam.  Volts along them change
nothing the loop or the focal camera sees, yet they are stroke: they bring electrodes nearer
their limits for no gain.  The loop and the calibration's plan hold the command's part in them
at the rest command, and each run reports what stands there (issue 32, item 5).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

if TYPE_CHECKING:
    from drivers.safety_limits import SafetyLimits


def rest_volts(limits: SafetyLimits, n_electrodes: int) -> np.ndarray:
    """(E,) V: the command the unseen modes are held at, the centre of the safety range: as far from
    both limits as a voltage can be (for a range symmetric about 0 V, no volts at all)."""
    return np.full(n_electrodes, 0.5 * (limits.min_v + limits.max_v))


def unseen_part(dropped: np.ndarray, volts: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """(E,) V: the part of `volts` away from `rest` that lies in the unseen modes `dropped`
    ((K, E), orthonormal rows: ControlMatrix.dropped)."""
    return dropped.T @ (dropped @ (np.asarray(volts, float) - rest))


class UnseenVolts(BaseModel):
    """The mirror's command measured against the modes the sensors do not see."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    modes: int = Field(description="mirror modes the loop does not control (its SVD drops them)")
    rms_v: float = Field(description="RMS over electrodes of the command's part in them, from rest (V)")
    peak_v: float = Field(description="the largest electrode's share of that part (V, absolute)")
    command_peak_v: float = Field(description="the largest distance of any electrode from rest (V), for scale")

    def summary(self) -> str:
        return (
            f"{self.rms_v:.1f} V RMS (largest electrode {self.peak_v:.1f} V) on the {self.modes} mirror modes the "
            f"sensors do not see; the command reaches {self.command_peak_v:.0f} V from rest"
        )


def measure_unseen(dropped: np.ndarray, volts: np.ndarray, limits: SafetyLimits) -> UnseenVolts:
    """The UnseenVolts of the command `volts` (E,) V for the loop's dropped modes `dropped` (K, E)."""
    v = np.asarray(volts, float)
    rest = rest_volts(limits, len(v))
    part = unseen_part(dropped, v, rest)
    return UnseenVolts(
        modes=int(dropped.shape[0]),
        rms_v=float(np.sqrt(np.mean(part**2))),
        peak_v=float(np.abs(part).max(initial=0.0)),
        command_peak_v=float(np.abs(v - rest).max(initial=0.0)),
    )
