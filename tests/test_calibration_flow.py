"""The calibration's control flow with a scripted bench: which update is kept, which undone, what is
restored after an error.  No optics: the Strehl ratio is a function of the reference, the
reconstructor a stub, so each rule is checked alone and fast (the slow tests run the real thing)."""

import shutil
from contextlib import nullcontext

import numpy as np
import pytest

from aoctl.control.calibrate import Acquisition, Calibration, CalibrationSettings, Cancelled, FocalEstimate
from aoctl.core.estimate import StrehlEstimate
from drivers.errors import DeviceError

N = 45
NCPA = np.zeros(N)
NCPA[[3, 4, 7, 10]] = [0.12, -0.08, 0.05, 0.04]  # waves: what the reference must cancel


def strehl_of(reference: np.ndarray) -> float:
    """Marechal: the focus sees NCPA + reference."""
    residual = NCPA + reference
    return float(np.exp(-((2 * np.pi) ** 2) * np.sum(residual[3:] ** 2)))


class StubLoop:
    def __init__(self) -> None:
        self.reference = np.zeros(N)
        self.converges = 0
        self.fail_converge = False
        self.control = None  # no interaction matrix: nothing to say about unseen modes
        self.tiptilt = None  # no tip/tilt mount: the mirror holds the pointing
        self.mount_holds_tilt = False

    def set_reference(self, coefficients) -> None:
        self.reference = np.array(coefficients, float)

    def holding(self, for_s: float):
        return nullcontext()

    def converge(self, max_steps=None) -> bool:
        if self.fail_converge:
            raise DeviceError("the mirror stopped answering")
        self.converges += 1
        return True


class StubCamera:
    sensor_shape = frame_shape = (128, 128)
    bit_depth = 12


class ScriptedCalibration(Calibration):
    """Acquisitions carry the Strehl ratio of the reference they were taken at."""

    def acquire(self, reference: np.ndarray, label: str | None = None) -> Acquisition:
        self.acquired.append(reference.copy())
        self.loop.set_reference(reference)  # as the real acquisition leaves the loop: on the reference
        k = len(self.config.diversity)
        acq = Acquisition(
            frames=np.ones((k, 1, 8, 8), np.uint16),
            averaged=np.ones((k, 8, 8)),
            wander_px=np.zeros((k, 1, 2)),
            backgrounds=np.zeros(k),
            exposures_s=np.full(k, 1e-3),
        )
        acq.true_strehl = strehl_of(reference)
        return acq

    def strehl(self, acq: Acquisition) -> StrehlEstimate:
        return StrehlEstimate(value=acq.true_strehl, uncertainty=0.001)


def calibration(tmp_path, estimates, should_abort=None, **settings) -> tuple[ScriptedCalibration, StubLoop]:
    """`estimates(k, reference)` gives the reconstruction after the k-th acquisition (k = 0 first);
    `should_abort(cal)` is asked before every iteration."""
    loop = StubLoop()
    calls = []

    def reconstruct(data) -> FocalEstimate:
        calls.append(1)
        return FocalEstimate(estimates(len(calls) - 1, loop.reference.copy()))

    config = CalibrationSettings(realisable_update=False, auto_exposure=False, register_focal=False, **settings)
    holder = []
    abort = (lambda: should_abort(holder[0])) if should_abort else (lambda: False)
    cal = ScriptedCalibration(loop, StubCamera(), reconstruct, config, tmp_path / "run", should_abort=abort)
    holder.append(cal)
    cal.acquired = []
    return cal, loop


def perfect(k, reference):
    return NCPA + reference  # the focus wavefront, exactly


def test_a_perfect_estimate_lands_in_one_step_and_the_best_reference_stays(tmp_path):
    cal, loop = calibration(tmp_path, perfect, iterations=3)
    result = cal.run()
    assert result.initial_strehl < 0.5
    assert result.iterations[0].strehl == pytest.approx(1.0)
    assert not any(r.rejected for r in result.iterations)
    assert np.allclose(loop.reference[3:], -NCPA[3:]) and np.allclose(result.reference, loop.reference)
    assert (tmp_path / "run" / "result.json").exists()
    assert len((tmp_path / "run" / "iterations.jsonl").read_text().splitlines()) == 3


def test_an_update_that_lowers_the_strehl_is_undone_and_the_next_gain_halved(tmp_path):
    def wrong_once(k, reference):
        if k == 1:
            return -3 * (NCPA + reference)  # a failed estimate: the next update triples the error
        return NCPA + reference

    cal, loop = calibration(tmp_path, lambda k, r: 0.5 * perfect(k, r) if k == 0 else wrong_once(k, r), iterations=3)
    result = cal.run()
    first, second, third = result.iterations
    assert not first.rejected and second.rejected and not third.rejected
    assert np.allclose(second.reference, first.reference)  # back on the best reference, measured again
    assert np.allclose(cal.acquired[3], first.reference)  # the retry
    # the update after a rejection has half the gain: half of the remaining error is left
    remaining = NCPA + np.array(third.reference)
    assert np.allclose(remaining[3:], 0.5 * (NCPA + np.array(first.reference))[3:])
    assert result.best_iteration == 3


def test_reject_worse_none_keeps_every_update(tmp_path):
    cal, _ = calibration(tmp_path, lambda k, r: -3 * perfect(k, r) if k == 1 else perfect(k, r), reject_worse=None)
    assert not any(r.rejected for r in cal.run().iterations)


def test_an_error_mid_run_restores_the_previous_reference_and_goes_up(tmp_path):
    def fails(k, reference):
        if k == 2:
            raise RuntimeError("reconstruction failed")
        return 0.5 * (NCPA + reference)

    cal, loop = calibration(tmp_path, fails, iterations=5)
    before = np.zeros(N)
    before[5] = 0.01
    loop.set_reference(before)
    with pytest.raises(RuntimeError, match="reconstruction failed"):
        cal.run()
    assert np.allclose(loop.reference, before)


def test_when_the_restore_fails_too_the_original_error_surfaces(tmp_path):
    def fails(k, reference):
        if k == 1:
            loop.fail_converge = True
            raise RuntimeError("reconstruction failed")
        return NCPA + reference

    cal, loop = calibration(tmp_path, fails, iterations=3)
    with pytest.raises(RuntimeError, match="reconstruction failed") as e:
        cal.run()
    assert any("restoring the previous reference failed too" in note for note in e.value.__notes__)


def test_an_abort_restores_the_reference(tmp_path):
    cal, loop = calibration(tmp_path, perfect, iterations=5, should_abort=lambda cal: len(cal.acquired) >= 2)
    with pytest.raises(Cancelled, match="previous reference is restored"):
        cal.run()
    assert np.allclose(loop.reference, 0.0)


def test_a_run_that_does_not_finish_says_how_it_ended_and_what_it_did(tmp_path):
    from aoctl.config import Config
    from aoctl.control.calibration_result import RunEnding
    from aoctl.control.report import read_run, write_report
    from aoctl.control.run_record import write_config

    cal, loop = calibration(tmp_path, perfect, iterations=5, should_abort=lambda cal: len(cal.acquired) >= 3)
    write_config(cal.run_dir, Config())
    with pytest.raises(Cancelled):
        cal.run()
    ending = RunEnding.model_validate_json((cal.run_dir / "ended.json").read_text())
    assert ending.state == "cancelled" and ending.reference_restored and ending.phase == "iteration 2"
    assert [i.iteration for i in ending.done.iterations] == [1, 2] and ending.done.best_iteration == 0
    assert np.allclose(ending.done.reference, 0.0) and not (cal.run_dir / "result.json").exists()
    shutil.rmtree(cal.run_dir / "frames")  # this scripted bench's frames are flat: no focus to show
    record = read_run(cal.run_dir)  # `aoctl report` reads it
    assert record.ending.state == "cancelled" and len(record.result.iterations) == 2
    html = next(p for p in write_report(cal.run_dir) if p.suffix == ".html").read_text()
    assert "This run did not finish: cancelled during iteration 2" in html and "was put back on the loop" in html


@pytest.mark.parametrize("error, state", [(KeyboardInterrupt(), "interrupted"), (DeviceError("cable"), "failed")])
def test_an_interrupt_or_a_failure_before_the_first_measurement_is_recorded_too(tmp_path, error, state):
    from aoctl.control.calibration_result import RunEnding

    def fails(k, reference):
        raise error

    cal, loop = calibration(tmp_path, fails, iterations=3)
    with pytest.raises(type(error)):
        cal.run()
    ending = RunEnding.model_validate_json((cal.run_dir / "ended.json").read_text())
    assert ending.state == state and ending.phase == "start" and ending.reference_restored
    assert ending.done is not None and ending.done.iterations == []  # the start was measured, nothing more


def test_stop_when_converged_ends_early(tmp_path):
    cal, _ = calibration(tmp_path, perfect, iterations=9, stop_when_converged=True)
    assert len(cal.run().iterations) == 2  # the second changes nothing


def test_a_calibration_through_a_mirrored_camera_says_so(tmp_path):
    """The scripted calibration, its reconstruction seen through a mirrored camera:
    the first update makes the focus worse, is undone, and the run says why."""
    from aoctl.control.orientation import coefficient_map

    mirror = coefficient_map(len(NCPA), True, 0.0)
    cal, _ = calibration(tmp_path, lambda k, reference: mirror @ (NCPA + reference), iterations=2)
    result = cal.run()
    assert result.iterations[0].rejected
    assert result.orientation_check.suspected and result.orientation_check.flip_x
    assert any("looks mirrored or turned" in w and "register_focal = true" in w for w in result.warnings)
    plain, _ = calibration(tmp_path / "plain", lambda k, reference: NCPA + reference, iterations=2)
    assert not plain.run().orientation_check.suspected
