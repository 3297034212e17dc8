"""The control's policies decide from numbers alone (aoctl/control/loop_policy.py, calibration_policy.py)."""

import numpy as np

from aoctl.control.calibration_policy import (
    TARGET_PEAK,
    BestSoFar,
    converged,
    damping_after,
    exposure_factor,
    exposure_found,
    update_gain,
)
from aoctl.control.calibration_result import IterationResult
from aoctl.control.calibration_settings import CalibrationSettings
from aoctl.control.loop_policy import PARKED_STEPS, SETTLE_STEPS, parked, settled


def test_the_loop_has_settled_below_the_target_or_when_its_error_stops_changing():
    assert settled([0.5, 0.2, 0.009], converge_rms_px=0.01)
    assert not settled([0.5, 0.4, 0.3, 0.2, 0.1], converge_rms_px=0.01)  # still falling
    flat = [0.5] + [0.1002, 0.1001, 0.1, 0.1001][: SETTLE_STEPS + 1]
    assert settled(flat, converge_rms_px=0.01)  # stuck at 0.1 px: settled (e.g. at the limits)
    assert not settled(flat[-SETTLE_STEPS:], converge_rms_px=0.01)  # too few steps to tell


def test_a_saturated_loop_is_parked_only_when_it_stopped_gaining():
    gaining = list(np.linspace(1.0, 0.5, 3 * PARKED_STEPS))
    assert not parked(gaining, saturated_run=len(gaining))
    stuck = [1.0, 0.9, 0.8] + [0.8, 0.85] * PARKED_STEPS
    assert parked(stuck, saturated_run=len(stuck))
    assert not parked(stuck, saturated_run=PARKED_STEPS - 1)  # not saturated long enough


def item(k: int, strehl: float) -> IterationResult:
    return IterationResult(iteration=k, strehl=strehl, residual_rms=0.0, coefficients=[], reference=[], seconds=0)


def test_an_update_is_kept_unless_it_lost_more_than_reject_worse_and_the_gain_halves_after_a_rejection():
    best = BestSoFar(0.8, 0, np.zeros(3))
    assert best.accepts(0.79, reject_worse=0.02) and not best.accepts(0.77, reject_worse=0.02)
    assert best.accepts(0.1, reject_worse=None)
    best.offer(0.9, 2, np.ones(3))
    best.offer(0.85, 3, np.full(3, 2.0))
    assert best.iteration == 2 and np.allclose(best.reference, 1.0)
    assert damping_after(True, 1.0) == 0.5 and damping_after(True, 0.5) == 0.25 and damping_after(False, 0.25) == 1
    c = CalibrationSettings(gain=0.8, later_gain=0.5)
    assert update_gain(1, 1.0, c) == 0.8 and update_gain(2, 0.5, c) == 0.25


def test_the_run_stops_when_two_iterations_measure_the_same():
    assert not converged([item(1, 0.9)])
    assert converged([item(1, 0.9), item(2, 0.9005)]) and not converged([item(1, 0.9), item(2, 0.95)])


def test_the_exposure_moves_the_peak_to_its_target_share_of_full_scale():
    full = 4095.0
    assert exposure_factor(full, full, full) == 0.3  # saturated: shorter, by a fixed step
    assert exposure_factor(100.0, 0.0, full) == 10.0  # dark
    assert np.isclose(exposure_factor(1000.0, 900.0, full) * 900.0, TARGET_PEAK * full)
    assert exposure_found(1.1, 0.01, 1.0) and not exposure_found(2.0, 0.01, 1.0)
    assert exposure_found(3.0, 1.0, 1.0)  # as long as it may be: it stays dim
