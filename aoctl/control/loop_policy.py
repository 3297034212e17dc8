"""The loop's decisions from its slope errors alone: has it settled, is it parked at the limits.  Tuned on
the project's simulator (seeds 0-9 of bench/calibration_protocol.py, docs/decisions.md)."""

from __future__ import annotations

SETTLE_STEPS = 3  # converged, too, when the slope error changed by under SETTLE_FRACTION over this many steps
SETTLE_FRACTION = 0.01
PARKED_STEPS = 10  # saturated this many steps in a row with no gain: parked() reports a fault


def settled(errors: list[float], converge_rms_px: float) -> bool:
    """Converged: the last RMS slope error (px) below converge_rms_px, or changed by no more than
    SETTLE_FRACTION of it over the last SETTLE_STEPS steps."""
    if errors[-1] < converge_rms_px:
        return True
    if len(errors) > SETTLE_STEPS:
        window = errors[-SETTLE_STEPS - 1 :]
        return max(window) - min(window) <= SETTLE_FRACTION * errors[-1]
    return False


def parked(history: list[float], saturated_run: int) -> bool:
    """The mirror has sat at its safety limits for PARKED_STEPS steps with no gain in slope error (no error
    in them 1 % below the best of this saturated run before them): a fault to report (the reference asks
    for more than the mirror makes), not a steady state.  `history`: the RMS slope error of every step,
    `saturated_run`: how many of the last were saturated."""
    if saturated_run < PARKED_STEPS or len(history) < PARKED_STEPS:
        return False
    window = history[-PARKED_STEPS:]
    before = history[-min(saturated_run, len(history)) : -PARKED_STEPS]  # this saturated run's, earlier
    if not before:
        before, window = window[: PARKED_STEPS // 2], window[PARKED_STEPS // 2 :]
    # no new best: on the tests' bench a saturated loop's error hops between levels 8-25 % apart from frame
    # to frame, so one frame against another, or one half-window against the other, says nothing of a trend
    return min(window) >= min(before) * (1 - SETTLE_FRACTION)
