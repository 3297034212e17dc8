"""The phase-conjugation loop: interaction matrix, control matrix, integrator, reference.

The loop drives the measured Shack-Hartmann slopes to the reference slopes: those the
reference wavefront (Noll coefficients, waves: what the lab's AO software exchanges)
implies on top of the flat-wavefront spot positions.  Every command goes to the mirror's
"loop" channel through the safety layer; a command beyond the limits is projected into
them (the loop saturates rather than stops) and counted.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from aoctl.core.cancel import raise_if_cancelled
from aoctl.core.optics.metrics import wavefront_rms
from aoctl.core.progress import StepCallback, silent
from drivers.camera import Camera
from drivers.channels import MirrorChannels
from drivers.projection import project

from .constrained_fit import ConstrainedFit
from .control_matrix import ControlMatrix, control_matrix
from .interaction import InteractionMeasurement
from .loop_policy import parked, settled
from .loop_settings import LoopSettings
from .settle import grab_settled
from .tiptilt import TipTiltServo
from .unseen import rest_volts, unseen_part
from .wfs import Measurement, ModalReconstructor, ShackHartmann

log = logging.getLogger("aoctl.loop")

# Tuned once on the project's simulator (seeds 0-9 of bench/calibration_protocol.py, see
# docs/decisions.md); constants, not settings, since nothing about a lab changes them.
DM_FIT_MODES = 105  # Noll modes fitted to the slopes: a fit to 25 aliases the mirror's finer shapes
DROPPED_MODE_WEIGHT = 0.002  # at the limits, the SVD's dropped mirror modes may make room at this cost
# Per step, the share of the command's part in the dropped modes that bleeds back to rest (aoctl/control/unseen.py):
# the saturated step may move them to make room, nothing else ever moves them back
DROPPED_LEAK = 0.1
TIPTILT_POKES = "interaction matrix: tip/tilt mount"  # the step its measurement reports


@dataclass(frozen=True)
class SaturatedFit:
    """The saturated step's least-squares problem for one control matrix, QR-factored once:
    [W D; dropped] = Q R; `q_slopes` = Q^T's slope rows (times W), `q_dropped` its dropped-mode rows."""

    q_slopes: np.ndarray
    q_dropped: np.ndarray
    r: np.ndarray
    fit: ConstrainedFit


@dataclass
class LoopStats:
    steps: int = 0
    residual_rms_px: float = float("nan")
    residual_rms_waves: float = float("nan")
    rate_hz: float = float("nan")
    latency_s: float = float("nan")  # frame delivered -> command applied
    saturations: int = 0
    saturated_run: int = 0  # consecutive steps, up to now, whose command was projected into the limits
    valid_subapertures: int = 0
    history: list[float] = field(default_factory=list)


class ClosedLoop:
    """Measure, compute voltages, apply, repeat (Rodimkov et al. sec. 4.2.1)."""

    def __init__(
        self,
        channels: MirrorChannels,
        camera: Camera,
        wfs: ShackHartmann,
        modal: ModalReconstructor,
        config: LoopSettings,
        tiptilt: TipTiltServo | None = None,
    ) -> None:
        self.channels, self.camera, self.wfs, self.modal, self.config = channels, camera, wfs, modal, config
        self.tiptilt = tiptilt  # a tip/tilt mount takes the tilt off the mirror once its interaction is measured
        self.interaction: np.ndarray | None = None
        self.interaction_noise: np.ndarray | None = None  # (2S, E) half the difference of its two passes
        self.control: ControlMatrix | None = None
        self.set_reference(np.zeros(modal.n_modes))
        self.stats = LoopStats()
        self.last: Measurement | None = None  # the measurement of the latest step
        self.last_frame = None  # and its camera frame
        self._fit_basis: np.ndarray | None = None  # Zernike slopes of DM_FIT_MODES modes (2S, M)
        self._fit: tuple[bytes, np.ndarray] | None = None  # (valid set, its modal fit matrix)
        self._t_last: float | None = None  # when the last command went out
        self._saturated_fit: SaturatedFit | None = None  # for the control matrix in use

    # --- calibration of the loop itself ------------------------------------------------
    def measure(self) -> Measurement:
        return self.wfs.measure(grab_settled(self.camera, self.channels.mirror)[0].pixels)

    def measure_interaction_matrix(self, step_progress: StepCallback = silent) -> np.ndarray:
        """Push-pull pokes of each electrode (and then each mirror mode) on top of the current command
        (aoctl/control/interaction.py): (2S, E) px per volt, with its noise; then the tip/tilt mount's two axes
        where there is one (aoctl/control/tiptilt.py); the control matrix follows."""
        measurement = InteractionMeasurement(self.channels, self.measure, self.wfs.sub.count, self.config)
        measured = measurement.run(step_progress)
        if self.tiptilt is not None:
            step_progress(TIPTILT_POKES, 0, 1)
            self.tiptilt.measure_interaction(lambda: self.measure().stacked())
            step_progress(TIPTILT_POKES, 1, 1)
        self.interaction, self.interaction_noise = measured.matrix, measured.noise
        self.update_control()
        return self.interaction

    @property
    def mount_holds_tilt(self) -> bool:
        """A tip/tilt mount with a measured interaction takes the tilt off the mirror."""
        return self.tiptilt is not None and self.tiptilt.interaction is not None

    def mirror_view(self, slopes: np.ndarray | None) -> np.ndarray | None:
        """(2S, ...) slopes as the mirror's control sees them: with the mount's directions projected out where
        the mount holds the tilt (rows of non-finite values stay so)."""
        if slopes is None or not self.mount_holds_tilt:
            return slopes
        bad = ~np.all(np.isfinite(slopes), axis=tuple(range(1, np.ndim(slopes))))
        out = self.tiptilt.project_out(np.nan_to_num(slopes))
        out[bad] = np.nan
        return out

    def update_control(self) -> None:
        """The control matrix from the interaction matrix and the loop config (zonal or modal); with a mount
        that holds the tilt, of the mirror's response less what the mount makes."""
        self.control = control_matrix(
            self.mirror_view(self.interaction), self.config, self.modal_fit_matrix(),
            self.mirror_view(self.interaction_noise),
        )  # fmt: skip
        self._saturated_fit = None
        note = self.noise_note()
        if note:
            log.warning("%s", note)

    def noise_note(self) -> str | None:
        """A line for the user when real-looking modes were dropped as within the matrix's noise, or None."""
        c = self.control
        if c is None or not c.dropped_for_noise:
            return None
        return (
            f"{c.dropped_for_noise} mirror modes are within the interaction matrix's noise and not controlled: "
            f"more frames per poke ([loop] poke_averages, now {self.config.poke_averages}; 4x the frames halve "
            "the noise) or a larger poke_v bring them in (a dim WFS lost 0.05 of Strehl this way: BENCHMARKS.md)"
        )

    def modal_fit_matrix(self) -> np.ndarray:
        """(M, 2S): stacked slopes -> Noll j = 2..DM_FIT_MODES over the subapertures valid in the interaction
        matrix and the latest frame (rows of invalid ones are zero).  Kept while that valid set holds."""
        if self._fit_basis is None:
            n = max(DM_FIT_MODES, self.config.modal_modes, self.modal.n_modes)
            self._fit_basis = ModalReconstructor(self.modal.sub, self.modal.geometry, n).slopes_per_wave[:, 1:]
        basis = self._fit_basis
        valid = np.ones(basis.shape[0], bool)
        if self.interaction is not None:
            valid &= np.all(np.isfinite(self.interaction), axis=1) & np.any(self.interaction != 0, axis=1)
        if self.last is not None:
            valid &= self.last.stacked()[1]
        key = np.packbits(valid).tobytes()
        if self._fit is None or self._fit[0] != key:
            fit = np.zeros((basis.shape[1], basis.shape[0]))
            fit[:, valid] = np.linalg.pinv(basis[valid])
            self._fit = (key, fit)
        return self._fit[1]

    # --- the reference -----------------------------------------------------------------
    def padded(self, coefficients: np.ndarray) -> np.ndarray:
        """Noll coefficients (waves) as the reference holds them: N = modal.n_modes, zeros beyond those given."""
        c = np.zeros(self.modal.n_modes)
        given = np.asarray(coefficients, float)[: self.modal.n_modes]
        c[: len(given)] = given
        return c

    def set_reference(self, coefficients: np.ndarray) -> None:
        c = self.padded(coefficients)
        self.reference = c
        self._reference_slopes = self.modal.slopes_per_wave @ c  # once per change, not per frame

    def out_of_range(self, coefficients: np.ndarray) -> str | None:
        """Why a reference (Noll, waves) is beyond what the WFS can measure, or None: a spot it asks for would
        sit outside its centroid window (half window_px from the flat-wavefront position), where the loop
        goes blind and runs away along whatever it no longer sees."""
        c = self.padded(coefficients)
        inside = np.tile(np.hypot(*self.modal.sub.pupil_yx.T) <= 1.0, 2)  # lenslet centre in the beam
        worst = float(np.abs(self.modal.slopes_per_wave[inside] @ c).max(initial=0.0))
        half = self.wfs.geometry.window_px / 2
        if worst <= half:
            return None
        return f"the reference moves a WFS spot by {worst:.1f} px, beyond the {half:g} px its centroid window allows"

    def reference_slopes(self) -> np.ndarray:
        """The slopes (2S,) px the reference implies: rows (all row slopes, then all column slopes)."""
        return self._reference_slopes

    # --- running -----------------------------------------------------------------------
    def holding(self, for_s: float):
        """`with loop.holding(s):` the mirror keeps its command through a computation of at most s seconds
        that cannot vouch for the control path on its way (drivers/heartbeat.py)."""
        return self.channels.mirror.hold(for_s)

    def step(self) -> float:
        """One iteration; returns the RMS slope error (px) over valid subapertures before the command."""
        if self.control is None:
            raise RuntimeError("measure the interaction matrix before closing the loop")
        raise_if_cancelled()  # a job's cancel, within a calibration (aoctl.core.cancel); nothing elsewhere
        self.channels.mirror.alive()  # a pass of the control path: a hung one lets the watchdog take the mirror
        frame = self.camera.grab()
        t_frame = time.perf_counter()
        m = self.wfs.measure(frame.pixels)
        self.last, self.last_frame = m, frame
        slopes, valid = m.stacked()
        error = np.where(valid, slopes - self.reference_slopes(), 0.0)
        rms = float(np.sqrt(np.mean(error[valid] ** 2))) if valid.any() else float("nan")
        full_error = error
        if self.mount_holds_tilt:  # the mount takes its share; the mirror the rest
            self.tiptilt.step(error)
            error = self.mirror_view(error)
        mirror = self.channels.mirror
        held = self.channels.get("loop")
        others = self.channels.total() - held
        dropped = self.control.dropped
        limits = mirror.command_limits  # the safety limits less a DAC step: allowed after rounding
        # the command's part in the dropped modes bleeds back to rest: a saturated step may have parked volts
        # there (and may push them again), another channel may have brought some; they are seen by nothing
        rest = rest_volts(limits, len(held))
        held = held - DROPPED_LEAK * unseen_part(dropped, held + others, rest)
        now = others + held * (1 - self.config.leak)
        wanted = now - self.config.gain * (self.control.matrix @ error)
        if limits.violations(wanted, mirror.neighbours) is None:
            self.stats.saturated_run = 0
        else:  # saturated: step towards the best command within the limits, not to a clipped one
            wanted = now + self.config.gain * (self._best_within_limits(now, rest, error) - now)
            self.stats.saturations += 1
            self.stats.saturated_run += 1
        allowed = project(limits, wanted, mirror.neighbours)  # a no-op but for rounding
        self.channels.set("loop", allowed - others)
        s = self.stats
        now = time.perf_counter()
        s.latency_s = now - t_frame
        if self._t_last is not None:
            s.rate_hz = 1.0 / max(now - self._t_last, 1e-9)
        self._t_last = now
        s.steps += 1
        s.residual_rms_px = rms
        s.valid_subapertures = int(m.valid.sum())
        s.residual_rms_waves = float(wavefront_rms(self.modal.fit(full_error, valid)))
        s.history.append(rms)
        return rms

    def _best_within_limits(self, now: np.ndarray, rest: np.ndarray, error: np.ndarray) -> np.ndarray:
        """Volts within the safety limits that minimise the predicted error |W (D (v - now) + error)|^2 of
        what the loop controls (W: all slopes, or the modes of modal control).  The mirror modes the
        loop's SVD drops may move to make room within the limits, at DROPPED_MODE_WEIGHT of the
        strongest mode's cost away from `rest` (unseen.rest_volts, where the unsaturated loop's leak
        takes them).

        The fixed point of a loop stepping towards this is the constrained least-squares command:
        unique, whatever path led to the limits, where clipping would let the command wander along them.
        """
        if self._saturated_fit is None:
            w = self.control.controlled
            d = self.kept_interaction() if w is None else w @ self.kept_interaction()
            dropped = DROPPED_MODE_WEIGHT * self.control.singular_values[0] * self.control.dropped
            q, r = np.linalg.qr(np.vstack([d, dropped]))
            qt = q[: d.shape[0]].T
            fit = ConstrainedFit(r, self.channels.mirror.command_limits, self.channels.mirror.neighbours)
            self._saturated_fit = SaturatedFit(qt if w is None else qt @ w, q[d.shape[0] :].T @ dropped, r, fit)
        f = self._saturated_fit
        start = now - self.control.matrix @ error
        # rows of d: D (v - now) = -error; rows of dropped: their modes at rest
        target = (f.r @ now) - f.q_dropped @ now + f.q_dropped @ rest - f.q_slopes @ error
        return f.fit.solve(target, start)

    def kept_interaction(self) -> np.ndarray:
        """(2S, E) the interaction matrix with the dropped modes' columns taken out: what a dropped mode
        seems to do is (mostly) noise, so no fit may use it to move the slopes; it only ever makes room."""
        dropped = self.control.dropped
        d = np.nan_to_num(self.mirror_view(self.interaction))
        return d - (d @ dropped.T) @ dropped

    def parked(self) -> bool:
        """The mirror has sat at its safety limits with no gain in slope error (loop_policy.parked)."""
        return parked(self.stats.history, self.stats.saturated_run)

    def restart_clock(self) -> None:
        """Forget when the last command went out (the loop starts again: no rate from the pause)."""
        self._t_last = None

    def set_gain(self, gain: float, leak: float | None = None) -> None:
        update = {"gain": gain} if leak is None else {"gain": gain, "leak": leak}
        self.config = LoopSettings.model_validate({**self.config.model_dump(), **update})

    def converge(self, max_steps: int | None = None) -> bool:
        """Step until the slope error is below converge_rms_px or has settled (True), or max_steps pass (False).

        Settled at the safety limits counts as converged: stepping on until parked lets a saturated loop
        drift (docs/decisions.md, "converge at the limits")."""
        errors: list[float] = []
        for _ in range(max_steps or self.config.max_steps):
            errors.append(self.step())
            if settled(errors, self.config.converge_rms_px):
                return True
        return False
