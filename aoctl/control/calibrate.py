"""NCPA calibration (Rodimkov et al. sec. 4.2): DM-made phase diversity, hybrid reconstruction, reference update.

Iteration k: a diversity set is acquired through the loop (aoctl/control/acquisition.py); the
hybrid method reconstructs the focus-path wavefront; the reference moves against the estimate
(times the gain); the Strehl ratio is measured from the in-focus image of the next acquisition
(with a longer exposure of it, so that the faint halo counts).  An update that lowers the
Strehl below the best by more than `reject_worse` (a failed estimate) is undone: the best
reference is restored and measured again, and the next step's gain is halved
(aoctl/control/calibration_policy.py).  The best reference is kept; on any failure or abort the
reference that was there before is restored (and the loop converged on it) before the error goes
up.  Every file of the run is written by aoctl/control/run_record.py.

About 350 lines on purpose: the run is one procedure (acquire, estimate, update, measure, keep or
undo, restore on failure) that a reviewer reads in order; what it decides from numbers is in
calibration_policy.py, what it measures in acquisition.py and strehl.py, what it writes in
run_record.py.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aoctl.core.cancel import abort_when
from aoctl.core.errors import Cancelled
from aoctl.core.optics.imaging import PhaseDiversityModel
from aoctl.core.optics.metrics import wavefront_rms
from aoctl.core.progress import StepCallback, silent
from calibration.dataset import PhaseDiversitySet
from drivers.truth import BenchTruth

from .acquisition import CANCELLED, DiversityAcquisition, model_shape
from .calibration_policy import BestSoFar, converged, damping_after, update_gain
from .calibration_result import (
    Acquisition,
    CalibrationResult,
    FocalEstimate,
    IterationResult,
    RunEnding,
    StrehlEstimate,
)
from .calibration_settings import CalibrationSettings
from .diversity_check import DIVERSITY_FIT_LINE, DiversityCheck, focal_path_advice, measure_diversity, wfs_scale
from .loop import ClosedLoop
from .orientation import OrientationCheck, check_orientation
from .planning import LAMBDA_D_PER_WAVE, plan_change
from .registration import FocalRegistration, RegistrationError
from .run_record import Notes, RunRecorder, new_run_dir, write_config
from .shape_registration import COUPLED_SHARE
from .strehl import focus_image
from .unseen import UnseenVolts, measure_unseen

log = logging.getLogger("aoctl.calibration")

__all__ = [
    "Acquisition",
    "Cancelled",
    "CalibrationSettings",
    "CalibrationResult",
    "FocalEstimate",
    "IterationResult",
    "RegistrationError",
    "model_shape",
    "new_run_dir",
    "write_config",
]

# the longest a reconstruction may keep the HV controller's heartbeat going without renewing its lease
# (drivers/heartbeat.py): one that hangs longer leaves the mirror to the controller's watchdog
RECONSTRUCTION_LEASE_S = 600.0
POINTING_TESTED_LD = 1.0  # planes this far (lambda F/D) from their mean position are reconstructed as co-pointed


@dataclass
class _Measured:
    strehl: StrehlEstimate
    true_strehl: float | None


@dataclass
class _RunState:
    reference: np.ndarray  # on the loop now, Noll waves
    estimate: np.ndarray  # of the focus wavefront at that reference, Noll waves
    best: BestSoFar
    damping: float = 1.0  # halved after each rejected update, back to 1 after an accepted one


class Calibration:
    """One calibration run on open devices (the simulated bench or the lab).

    `reconstruct` turns a diversity set into a FocalEstimate; `should_abort` is checked before every
    plane and iteration; `step_progress` gets (what, done, total) of the steps within an iteration."""

    def __init__(
        self,
        loop: ClosedLoop,
        focal_camera,
        reconstruct: Callable[[PhaseDiversitySet], FocalEstimate],
        config: CalibrationSettings,
        run_dir: Path,
        truth: BenchTruth | None = None,
        should_abort: Callable[[], bool] = lambda: False,
        step_progress: StepCallback = silent,
    ) -> None:
        self.loop, self.camera, self.reconstruct, self.config = loop, focal_camera, reconstruct, config
        self.run_dir = Path(run_dir)
        self.truth = truth  # a simulator's truth (drivers.truth), None on hardware
        self.notes = Notes()
        self.recorder = RunRecorder(self.run_dir, config.run_root)
        self.acquisition = DiversityAcquisition(
            loop, focal_camera, config, self.recorder, self.notes, truth, should_abort, step_progress
        )
        self.shape = self.acquisition.shape
        self.focus = self.acquisition.focus
        self.diversity_check: DiversityCheck | None = None
        self.orientation_check: OrientationCheck | None = None
        self._updates: list[tuple[np.ndarray, np.ndarray]] = []  # (reference change, reconstruction's change)
        self._phase = "start"  # what the acquisition under way is for, as progress names it
        self.plane_shift_px: np.ndarray | None = None
        self.plane_unexplained: tuple[float, ...] | None = None  # the last estimate's, per plane
        self._diversity_deferred: float | None = None  # the worst plane's share when the check last had to wait
        self._first: _Measured | None = None  # the start's measurement, once made
        self._results: list[IterationResult] = []  # the iterations done so far
        self._room_strehl: float | None = None  # what the last plan's use of the unseen modes bought
        self._unseen_initial: UnseenVolts | None = None
        self._pointing_cost: float | None = None  # what holding the pointing cost the last plan

    @property
    def registration(self) -> FocalRegistration | None:
        return self.acquisition.registration

    @property
    def warnings(self) -> list[str]:
        return self.notes.lines

    # --- steps -------------------------------------------------------------------------
    def acquire(self, reference: np.ndarray) -> Acquisition:
        """The planes of `reference` + alpha Z_4 (DiversityAcquisition.acquire)."""
        return self.acquisition.acquire(reference, self._phase)

    def register(self, reference: np.ndarray) -> FocalRegistration:
        return self.acquisition.register(reference)

    def focus_image(self, acq: Acquisition) -> np.ndarray:
        return focus_image(acq, self.focus, self.acquisition.full_scale)

    def strehl(self, acq: Acquisition) -> StrehlEstimate:
        return self.acquisition.strehl(acq)

    def check_diversity(self, acq: Acquisition, estimate: np.ndarray) -> DiversityCheck | None:
        """Measure the diversity the focal camera saw on `acq` (aoctl/control/diversity_check.py); a warning
        when it is off the configured one.  The result keeps it.  It waits (None) while the estimate leaves more
        than DIVERSITY_FIT_LINE of a plane's signal unexplained: the model's planes then do not stand for the
        frames, and the reading is off either way (docs/decisions.md)."""
        c = self.config
        worst = max(self.plane_unexplained or (0.0,))
        if worst > DIVERSITY_FIT_LINE:
            self._diversity_deferred = worst
            log.info("diversity check deferred: %.1f%% of a plane's signal unexplained", 1e2 * worst)
            return None
        model = PhaseDiversityModel(c.modes, 128, self.shape, c.pixel_scale)
        images = acq.averaged - acq.backgrounds[:, None, None]
        try:
            check = measure_diversity(images, np.asarray(c.diversity), estimate, model)
        except ValueError as e:
            self.notes.warn(f"the diversity could not be measured: {e}")
            return None
        if check is not None:
            check = check.model_copy(update={"wfs_scale": wfs_scale(acq.wfs_defocus, np.asarray(c.diversity))})
            log.info("%s", check.summary())
            if not check.made_by_mirror:
                self.notes.warn(
                    f"{check.summary()}: the mirror did not make the diversity the reconstruction assumes (at its "
                    "safety limits, or the loop not converged on the planes): a smaller diversity, or a reference "
                    "nearer what the mirror can hold"
                )
            if check.focal_path_off:
                reg = self.acquisition.registration
                coupled = None if reg is None or reg.method == "shapes" else reg.companion_share  # the scale's cause
                self.notes.warn(f"{check.summary()}: {focal_path_advice(check, coupled, COUPLED_SHARE)}")
        self.diversity_check = check
        return check

    def unseen(self) -> UnseenVolts | None:
        """The mirror's command now against the modes the loop does not see (unseen.py)."""
        control = self.loop.control
        if control is None:
            return None
        channels = self.loop.channels
        return measure_unseen(control.dropped, channels.total(), channels.mirror.command_limits)

    def check_orientation(self, update: np.ndarray, change: np.ndarray) -> None:
        """Add one update of the reference and the change of the focal reconstruction it made (Noll, waves) to
        the orientation check; a camera that looks mirrored or turned is said once."""
        n = min(len(change), len(update), self.config.modes)
        self._updates.append((np.asarray(update[:n], float), np.asarray(change[:n], float)))
        u, d = (np.stack(x) for x in zip(*self._updates, strict=True))
        self.orientation_check = check = check_orientation(u, d)
        if check is not None and check.suspected:
            fix = "check register_focal's result" if self.registration is not None else "set register_focal = true"
            self.notes.warn_once(
                f"{check.summary()}: the focal camera looks mirrored or turned against the WFS, and the updates "
                f"then make the focus worse; {fix}"
            )

    def estimate(self, acq: Acquisition) -> np.ndarray:
        """The focus wavefront's Noll coefficients (waves) from `acq`; the reconstruction's warnings and
        each plane's position are kept (`warnings`, `plane_shift_px`)."""
        c = self.config
        data = PhaseDiversitySet(
            images=acq.averaged[None],
            diversity=np.asarray(c.diversity),
            pixel_scale=c.pixel_scale,
            kind="intensity",
            saturation=self.acquisition.full_scale,
        )
        # the mirror keeps the last command meanwhile; run's cancel scope stops the search within one evaluation
        with self.loop.holding(RECONSTRUCTION_LEASE_S):
            out = self.reconstruct(data)
        for line in out.warnings:
            self.notes.warn_once(f"focal reconstruction: {line}")
        self.plane_shift_px = out.shift_px
        self.plane_unexplained = out.unexplained
        if out.shift_px is not None:
            apart = np.linalg.norm(out.shift_px - out.shift_px.mean(axis=0), axis=1).max() * c.pixel_scale
            if apart > POINTING_TESTED_LD:
                self.notes.warn_once(
                    f"the diversity planes lie up to {apart:.2f} lambda F/D from their mean position, beyond the "
                    f"{POINTING_TESTED_LD:g} the reconstruction is tested for: the beam moves between the planes"
                )
        return out.coefficients

    # --- the run -----------------------------------------------------------------------
    def run(self, progress: Callable[[IterationResult], None] | None = None) -> CalibrationResult:
        """Iterate; the best reference stays on the loop.  On any error or abort the reference that
        was there before is restored (and the loop converged on it) before the error goes up."""
        self.recorder.start()
        initial = self.loop.reference.copy()
        try:
            # a cancel is seen at every loop step and frame too; the restore below runs outside this scope
            with abort_when(self.acquisition.should_abort, CANCELLED):
                first, state, results = self._iterate(initial, progress)
                self._phase = f"final measurement (iteration {state.best.iteration}'s reference)"
                final = self.acquire(state.best.reference)  # leaves the loop converged on it
                final_strehl = self.strehl(final)
                self.recorder.frames("final", final, self.config.diversity, final_strehl)
        except BaseException as error:
            restored = self._restore(initial, error)
            self._record_ending(error, initial, restored)
            raise
        result = self._result(
            first,
            results,
            state.best.reference,
            state.best.iteration,
            final_strehl=final_strehl.value,
            final_strehl_uncertainty=final_strehl.uncertainty,
            final_true_strehl=final.true_strehl,
            fitting_limit_strehl=self._fitting_limit(within_limits=True),
            fitting_limit_unlimited_strehl=self._fitting_limit(within_limits=False),
            fitting_limit_held_strehl=self._fitting_limit(within_limits=True, hold_pointing=True),
            fitting_limit_free_strehl=self._fitting_limit(within_limits=True, hold_pointing=False),
            tiptilt=None if self.loop.tiptilt is None else self.loop.tiptilt.summary(),
        )
        self.recorder.result(result)
        return result

    def _result(
        self, first: _Measured, iterations: list[IterationResult], reference: np.ndarray, best: int, **more
    ) -> CalibrationResult:
        """The run's result from what it measured; `more`: the final measurement and the fitting limits."""
        return CalibrationResult(
            initial_strehl=first.strehl.value,
            initial_strehl_uncertainty=first.strehl.uncertainty,
            initial_true_strehl=first.true_strehl,
            iterations=list(iterations),
            reference=reference.tolist(),
            best_iteration=best,
            run_dir=str(self.run_dir),
            truth_available=self.truth is not None,
            registration=self.registration,
            diversity_check=self.diversity_check,
            orientation_check=self.orientation_check,
            unseen_initial=self._unseen_initial,
            warnings=self.warnings,
            **more,
        )

    def _iterate(
        self, initial: np.ndarray, progress: Callable[[IterationResult], None] | None
    ) -> tuple[_Measured, _RunState, list[IterationResult]]:
        c = self.config
        self._phase = "start"
        acq = self.acquire(initial)
        first = self._first = _Measured(self.strehl(acq), acq.true_strehl)
        self.recorder.frames("iteration_00", acq, c.diversity, first.strehl)
        self._unseen_initial = self.unseen()
        state = _RunState(initial.copy(), self.estimate(acq), BestSoFar(first.strehl.value, 0, initial.copy()))
        self.check_diversity(acq, state.estimate)
        results = self._results
        for k in range(1, c.iterations + 1):
            self.acquisition.check_abort()
            item = self.iteration(k, state, initial)
            results.append(item)
            self.recorder.iteration(item)
            if progress is not None:
                progress(item)
            if c.stop_when_converged and converged(results):
                break
        if self.diversity_check is None and self._diversity_deferred is not None:
            self.notes.warn(
                f"the diversity was not checked: every estimate left over {DIVERSITY_FIT_LINE:.0%} of a plane's "
                f"signal unexplained ({self._diversity_deferred:.0%} at the last), so the model's planes do not "
                "stand for the frames: the calibration's modes fewer than the aberration holds, or optics unlike "
                "the model (a relay magnification or a stop in the focal path)"
            )
        return first, state, results

    def iteration(self, k: int, state: _RunState, initial: np.ndarray) -> IterationResult:
        """Move the reference against the estimate, measure, keep or undo (`accepts`), estimate again."""
        t0 = time.perf_counter()
        before, before_reference = state.estimate, state.reference
        reference = self.next_reference(k, state, initial)
        self._phase = f"iteration {k}"
        acq = self.acquire(reference)
        strehl = self.strehl(acq)
        self.recorder.frames(f"iteration_{k:02d}", acq, self.config.diversity, strehl)
        rejected = not state.best.accepts(strehl.value, self.config.reject_worse)
        rejected_strehl = strehl.value if rejected else None
        if rejected:  # a failed estimate made it worse: back to the best reference, measured afresh
            self.check_orientation(reference - before_reference, self.estimate(acq) - before)
            reference = state.best.reference.copy()
            self._phase = f"iteration {k}: rejected, the best reference again"
            acq = self.acquire(reference)
            strehl = self.strehl(acq)
            self.recorder.frames(f"iteration_{k:02d}_rejected_retry", acq, self.config.diversity, strehl)
        state.damping = damping_after(rejected, state.damping)
        self.loop.set_reference(reference)
        state.reference = reference
        state.estimate = self.estimate(acq)
        if not rejected:
            self.check_orientation(reference - before_reference, state.estimate - before)
        if self.diversity_check is None and self._diversity_deferred is not None:
            self.check_diversity(acq, state.estimate)
        state.best.offer(strehl.value, k, reference)
        return IterationResult(
            iteration=k,
            strehl=strehl.value,
            strehl_uncertainty=strehl.uncertainty,
            residual_rms=float(wavefront_rms(state.estimate)),
            coefficients=state.estimate.tolist(),
            reference=reference.tolist(),
            seconds=time.perf_counter() - t0,
            true_strehl=acq.true_strehl,
            rejected=rejected,
            rejected_strehl=rejected_strehl,
            plane_shift_px=None if self.plane_shift_px is None else self.plane_shift_px.tolist(),
            wander_px=float(np.sqrt(np.mean(np.sum(acq.wander_px**2, axis=-1)))),
            unseen=self.unseen(),
            unseen_room_strehl=None if rejected else self._room_strehl,
            pointing_cost_strehl=self._pointing_cost,
        )

    def next_reference(self, k: int, state: _RunState, initial: np.ndarray) -> np.ndarray:
        """The reference of iteration k: the last one moved by -gain x the estimate in Noll 4..modes (as far
        as the mirror can make it with realisable_update, keeping the finer modes and the pointing)."""
        c = self.config
        g = update_gain(k, state.damping, c)
        change = np.zeros_like(state.reference)
        change[: c.modes] = -g * state.estimate[: c.modes]
        if c.realisable_update:
            # a tip/tilt mount holds the pointing (aoctl/control/tiptilt.py): the mirror's plan is the free one,
            # and the tilt it makes stays off the reference, where the mount takes it away
            mount = self.loop.mount_holds_tilt
            pointing = initial[1:3] if c.hold_pointing and not mount else None
            planned = plan_change(
                self.loop,
                change,
                c.modes,
                fine=initial[c.modes :],
                pointing=pointing,
                budget_waves=c.pointing_budget_lambda_d / LAMBDA_D_PER_WAVE,
            )
            change, self._room_strehl = planned.change, planned.room_strehl
            self._pointing_cost = 0.0 if mount else planned.pointing_cost_strehl
            if mount:
                change[1:3] = 0.0
        reference = state.reference + change
        if not c.realisable_update:
            reference[:3] = 0.0
        return reference

    def _restore(self, initial: np.ndarray, error: BaseException) -> bool:
        """Put the previous reference back after `error`; a failure here is logged and noted on `error`,
        never raised in its place.  True when it is back."""
        try:
            self.loop.set_reference(initial)
            self.loop.converge()
        except Exception as failure:  # noqa: BLE001 - the original error is the one to report
            log.error("after %s, restoring the previous reference failed too: %s", error, failure)
            error.add_note(f"restoring the previous reference failed too: {failure}")
            return False
        return True

    def _record_ending(self, error: BaseException, initial: np.ndarray, restored: bool) -> None:
        """ended.json: how the run ended and what it had done; a failure to write it is logged, not raised."""
        if isinstance(error, Cancelled):
            state = "cancelled"
        elif isinstance(error, KeyboardInterrupt | SystemExit):
            state = "interrupted"
        else:
            state = "failed"
        message = str(error).splitlines()[0] if str(error) else type(error).__name__
        # what it had done, its reference the one restored (iteration 0's)
        done = None if self._first is None else self._result(self._first, self._results, initial, 0)
        ending = RunEnding(
            state=state, message=message, phase=self._phase, time=time.time(), reference_restored=restored, done=done
        )
        try:
            self.recorder.ending(ending)
        except Exception as failure:  # noqa: BLE001 - the original error is the one to report
            log.error("could not record how the run ended: %s", failure)

    def _fitting_limit(self, within_limits: bool, hold_pointing: bool | None = None) -> float | None:
        """The truth's best Strehl for this mirror (None on hardware): within the safety limits, or not;
        with the focal spot held where it is when `hold_pointing` (by default: as the calibration holds it)."""
        if self.truth is None:
            return None
        mirror = self.loop.channels.mirror
        hold = self.config.hold_pointing if hold_pointing is None else hold_pointing
        hold = hold and not self.loop.mount_holds_tilt  # a mount holds the spot at no cost to the mirror
        if within_limits:
            return self.truth.fitting_limit_strehl(mirror.limits, mirror.neighbours, hold_pointing=hold)
        return self.truth.fitting_limit_strehl(None, None, hold_pointing=hold)
