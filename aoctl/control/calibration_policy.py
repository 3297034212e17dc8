"""The calibration's decisions from numbers alone, no device: keep or undo an update, when to stop, how
far to move the reference, how to change an exposure.  Tuned on the simulated bench's seeds 0-9
(docs/decisions.md)."""

from __future__ import annotations

import numpy as np

from .calibration_result import IterationResult
from .calibration_settings import CalibrationSettings

TARGET_PEAK = 0.6  # auto-exposure: the brightest pixel at this share of full scale
CONVERGED_STREHL_CHANGE = 0.002  # stop_when_converged: a Strehl change below this between iterations


class BestSoFar:
    """The best Strehl ratio measured so far, its iteration and its reference."""

    def __init__(self, strehl: float, iteration: int, reference: np.ndarray) -> None:
        self.strehl, self.iteration, self.reference = strehl, iteration, reference.copy()

    def accepts(self, strehl: float, reject_worse: float | None) -> bool:
        """Whether an update that measured `strehl` stands: not more than reject_worse below the best."""
        return reject_worse is None or strehl >= self.strehl - reject_worse

    def offer(self, strehl: float, iteration: int, reference: np.ndarray) -> None:
        if strehl > self.strehl:
            self.strehl, self.iteration, self.reference = strehl, iteration, reference.copy()


def converged(results: list[IterationResult]) -> bool:
    """stop_when_converged: the last two iterations' Strehl ratios within CONVERGED_STREHL_CHANGE."""
    return len(results) > 1 and abs(results[-1].strehl - results[-2].strehl) < CONVERGED_STREHL_CHANGE


def damping_after(rejected: bool, damping: float) -> float:
    """The next update's share of the gain: halved after a rejected update, whole after an accepted one."""
    return 0.5 * damping if rejected else 1.0


def update_gain(k: int, damping: float, config: CalibrationSettings) -> float:
    """The gain of iteration k's reference change (later_gain after the first, if set)."""
    return damping * (config.gain if k == 1 or config.later_gain is None else config.later_gain)


def exposure_factor(max_adu: float, peak_adu: float, full_adu: float) -> float:
    """What to multiply the exposure by so that the brightest pixel (peak_adu above the background) sits at
    TARGET_PEAK of full scale: 0.3 when saturated (its peak says nothing of how much), 10 when dark."""
    if max_adu >= full_adu:
        return 0.3
    if peak_adu <= 0:
        return 10.0
    return TARGET_PEAK * full_adu / peak_adu


def exposure_found(factor: float, exposure_s: float, max_exposure_s: float) -> bool:
    """The exposure is good enough: within 20-25 % of the target, or as long as it may be and still dim."""
    return 0.8 < factor < 1.25 or (factor > 1 and exposure_s >= max_exposure_s)
