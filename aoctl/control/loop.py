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
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from aoctl.optics.metrics import wavefront_rms
from drivers.camera import Camera
from drivers.channels import MirrorChannels
from drivers.projection import project

from .constrained_fit import ConstrainedFit
from .settle import grab_settled
from .wfs import Measurement, ModalReconstructor, ShackHartmann

log = logging.getLogger("aoctl.loop")

# Tuned once on the project's simulator (seeds 0-9 of bench/calibration_protocol.py, see
# docs/decisions.md); constants, not settings, since nothing about a lab changes them.
DM_FIT_MODES = 105  # Noll modes fitted to the slopes: a fit to 25 aliases the mirror's finer shapes
DROPPED_MODE_WEIGHT = 0.002  # at the limits, the SVD's dropped mirror modes may make room at this cost
SETTLE_STEPS = 3  # converged, too, when the slope error changed by under SETTLE_FRACTION over this many steps
SETTLE_FRACTION = 0.01
# Per step, the share of the loop's volts in the dropped modes that bleeds back towards the other channels'
# command: the saturated step may move them to make room, nothing else ever moves them back
DROPPED_LEAK = 0.1
PARKED_STEPS = 10  # saturated this many steps in a row with no gain: parked() reports a fault
# Noll modes of the reference: more than the calibration corrects, so that a reference moved by what the
# mirror makes (its finer shapes included) is one the loop can reach (seed 2: 25 modes stalled, 45 reached 0.992)
REFERENCE_MODES = 45
# A measured mode is kept only above this multiple of the interaction matrix's noise along one mode: the
# plate's null pattern sits at 1.0 of it, its weakest real modes at 1.6-1.9 (the default bench, the
# tests' coarse lenslets), so 1.25 drops only what the WFS cannot tell from noise (docs/decisions.md)
NOISE_MARGIN = 1.25
# The modal pass of the interaction matrix (ClosedLoop._modal_pass): every mirror mode poked push-pull again as a
# mode, the weak ones (the most volts per slope) far harder than one electrode at a time can.  Zonally a free
# plate's tilt-like modes measured at 1.0-1.3x their noise (dropped), a 4x dimmer WFS lost 12 modes
# (docs/decisions.md, "The interaction matrix's weak modes")
MODAL_POKE_SPOT_SHARE = 1.0  # no spot moved farther than this share of the farthest a zonal poke moved one
MODAL_POKE_FACTOR = 5.0  # no electrode moved farther than this many times poke_v
# Modes dropped as within the noise are reported (noise_note) above this share of the largest singular value:
# a real mode lost to a noisy WFS; below it sit the plate's null patterns, measured at 0.005 with modal pokes
NOTABLE_MODE_SHARE = 0.05


class LoopConfig(BaseModel):
    """config.toml [loop]."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    gain: float = Field(0.5, gt=0, le=1.0, description="integrator gain per step")
    leak: float = Field(0.0, ge=0, lt=1, description="integrator leak per step")
    poke_v: float = Field(20.0, gt=0, description="push-pull amplitude of the interaction matrix, volts")
    poke_averages: int = Field(1, ge=1, le=100, description="WFS frames averaged per poke")
    modal_pokes: bool = Field(
        True,
        description="after the zonal pokes, poke each mirror mode of their SVD again, as a mode, the weak ones far "
        "harder than one electrode at a time can (ClosedLoop._modal_pass): modes the zonal pokes leave within "
        "their noise are measured and kept",
    )
    modes_kept: int | None = Field(None, ge=1, description="truncated SVD: modes kept (None: by threshold)")
    svd_threshold: float = Field(0.01, ge=0, lt=1, description="drop singular values below this share of the largest")
    control: Literal["zonal", "modal"] = Field(
        "zonal",
        description="zonal: truncated SVD of the interaction matrix on all slopes; modal: Noll modes 2..modal_modes "
        "of the slopes (fitted with DM_FIT_MODES) driven through the DM-to-Zernike matrix",
    )
    modal_modes: int = Field(25, ge=3, le=200, description="modal control: the Noll modes the loop corrects")
    converge_rms_px: float = Field(
        0.01, gt=0, description="converged when the RMS slope error (px) is below this, or stops changing"
    )
    max_steps: int = Field(60, ge=1, description="steps to wait for convergence")


@dataclass
class ControlMatrix:
    """Slopes (2S,) px -> volts (E,); from the truncated SVD of the interaction matrix."""

    matrix: np.ndarray
    singular_values: np.ndarray
    modes_kept: int
    dropped: np.ndarray  # (E - modes_kept, E) the mirror modes (volts, orthonormal) the SVD drops
    controlled: np.ndarray | None = None  # modal control: slopes -> the modes it drives (None: all slopes)
    noise_floor: float = 0.0  # px/V: NOISE_MARGIN x the RMS over modes of the matrix's noise along each (0: unknown)
    dropped_for_noise: int = 0  # modes above NOTABLE_MODE_SHARE (and svd_threshold) dropped as within that noise


def truncated_pinv(matrix: np.ndarray, config: LoopConfig, noise: np.ndarray | None = None) -> ControlMatrix:
    """Pseudo-inverse keeping modes_kept singular values, or those above both svd_threshold x the largest
    and NOISE_MARGIN x the measurement noise along that mode (`noise`, same shape as `matrix`: |noise v|
    for the mode's volts v).  A mode the measurement cannot tell from its noise is never integrated: its
    volts would wind up on the noise, however small its optical effect."""
    u, s, vt = np.linalg.svd(matrix, full_matrices=False)
    along = np.zeros_like(s) if noise is None else np.linalg.norm(np.nan_to_num(noise) @ vt.T, axis=0)
    above = s >= config.svd_threshold * s[0]
    measured = s > NOISE_MARGIN * along
    keep = config.modes_kept or int(np.argmin(np.append(above & measured, False)))  # the leading run of both
    keep = min(keep, len(s))
    notable = int(np.sum(above & (s >= NOTABLE_MODE_SHARE * s[0])))
    inv = np.zeros_like(s)
    inv[:keep] = 1.0 / s[:keep]
    return ControlMatrix(
        (vt.T * inv) @ u.T,
        s,
        keep,
        vt[keep:],
        noise_floor=NOISE_MARGIN * float(np.sqrt(np.mean(along**2))),
        dropped_for_noise=max(notable - keep, 0),
    )


def control_matrix(
    interaction: np.ndarray,
    config: LoopConfig,
    modal_fit: np.ndarray | None = None,
    noise: np.ndarray | None = None,
) -> ControlMatrix:
    """Slopes (2S,) px -> volts (E,).

    zonal: the truncated pseudo-inverse of the interaction matrix.  modal: `modal_fit` (M, 2S)
    takes slopes to Noll coefficients j = 2..M+1 (a fit with more modes than are corrected, so
    the mirror's finer shapes do not alias into the corrected ones); the DM-to-Zernike matrix of
    the corrected modes j = 2..modal_modes is inverted, so the loop moves the mirror only as far
    as those modes need (least norm) and never winds up what it does not correct.
    `noise` (2S, E), the interaction matrix's measurement noise, sets the floor below which no
    mode is kept (truncated_pinv).
    """
    if config.control == "zonal" or modal_fit is None:
        return truncated_pinv(interaction, config, noise)
    corrected = modal_fit[: config.modal_modes - 1]  # rows j = 2..modal_modes
    dm_to_zernike = corrected @ interaction
    inverse = truncated_pinv(dm_to_zernike, config, None if noise is None else corrected @ np.nan_to_num(noise))
    return ControlMatrix(
        inverse.matrix @ corrected,
        inverse.singular_values,
        inverse.modes_kept,
        inverse.dropped,
        corrected,
        inverse.noise_floor,
        inverse.dropped_for_noise,
    )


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
        config: LoopConfig,
    ) -> None:
        self.channels, self.camera, self.wfs, self.modal, self.config = channels, camera, wfs, modal, config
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
        self._saturated_fit: tuple | None = None  # (Q^T of the slopes, of the dropped modes, R, its fit)

    # --- calibration of the loop itself ------------------------------------------------
    def measure(self) -> Measurement:
        return self.wfs.measure(grab_settled(self.camera, self.channels.mirror)[0].pixels)

    def measure_interaction_matrix(self, progress=None) -> np.ndarray:
        """Push-pull pokes of each electrode on top of the current command: (2S, E) px per volt.

        Each electrode is poked push-pull twice in a row: the matrix is the mean of the two passes,
        and half their difference (`interaction_noise`, the same noise statistics as the mean, but
        no signal) tells which measured modes are real (control_matrix).  With `modal_pokes` the
        mirror modes of that matrix are then poked the same way (_modal_pass), and the matrix and its
        noise are what they measured.  `progress(done, total)` after each electrode or mode."""
        c = self.config
        n = self.channels.mirror.n_electrodes
        total = 2 * n if c.modal_pokes else n
        always_valid = np.ones(2 * self.wfs.sub.count, bool)
        passes: list[list[np.ndarray]] = [[], []]
        for e in range(n):
            poke = np.zeros(n)
            poke[e] = c.poke_v
            for columns, column in zip(passes, self._push_pull(poke, always_valid), strict=True):
                columns.append(column / c.poke_v)
            if progress is not None:
                progress(e + 1, total)
        first, second = (np.stack(columns, axis=1) for columns in passes)
        if c.modal_pokes:
            first, second = self._modal_pass(first, second, always_valid, progress)
        # a subaperture dark or saturated in any poke's frame (a dim edge lenslet near min_flux_fraction
        # flickers) has zeros mixed into its rows: it is left out of the matrix, not half measured
        first[~always_valid], second[~always_valid] = 0.0, 0.0
        self.interaction = (first + second) / 2
        self.interaction_noise = (first - second) / 2
        self.update_control()
        return self.interaction

    def _push_pull(self, poke_volts: np.ndarray, always_valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Two push-pull measurements of `poke_volts` (E,) on top of the calibration channel: the slopes
        (2S,) per unit of the poke from each; subapertures invalid in any frame are cleared in always_valid."""
        c = self.config
        base = self.channels.get("calibration")

        def slopes() -> np.ndarray:
            s, v = self.measure().stacked()
            always_valid[:] &= v
            return s

        out = []
        try:
            for _ in range(2):
                diff = 0.0
                for sign in (1.0, -1.0):
                    self.channels.set("calibration", base + sign * poke_volts)
                    diff = diff + sign * np.mean([slopes() for _ in range(c.poke_averages)], axis=0)
                out.append(diff / 2)
        finally:
            self.channels.set("calibration", base)
        return out[0], out[1]

    def _modal_pass(
        self, first: np.ndarray, second: np.ndarray, always_valid: np.ndarray, progress=None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The two passes (2S, E) with every mirror mode measured again as a mode: each mode of their mean's SVD
        (volts v_i, unit norm) is poked at the largest amplitude that moves no spot farther than
        MODAL_POKE_SPOT_SHARE of the farthest a zonal poke moved one, no electrode farther than
        MODAL_POKE_FACTOR x poke_v, and keeps within the safety limits.  Along v_i the two measurements
        (zonal and modal, pass by pass) are then averaged with weights by their noise along v_i: a weak mode
        is what its hard modal poke measured, a strong one the mean of two alike."""
        c = self.config
        zonal = np.nan_to_num((first + second) / 2)
        first, second = np.nan_to_num(first), np.nan_to_num(second)
        n = zonal.shape[1]
        vt = np.linalg.svd(zonal, full_matrices=False)[2]
        reach_px = MODAL_POKE_SPOT_SHARE * float(np.abs(zonal).max()) * c.poke_v
        now = self.channels.total()
        for i, v in enumerate(vt):
            amplitude = min(
                reach_px / max(float(np.abs(zonal @ v).max()), 1e-12), MODAL_POKE_FACTOR * c.poke_v / np.abs(v).max()
            )
            while amplitude >= c.poke_v / 2 and self._beyond_limits(now, amplitude * v):
                amplitude *= 0.8  # near the limits: a smaller poke, never one beyond them
            if amplitude >= c.poke_v / 2:  # the loop above left it within the limits
                one, two = (r / amplitude for r in self._push_pull(amplitude * v, always_valid))
                zonal_one, zonal_two = first @ v, second @ v
                zonal_var = float(np.sum(((zonal_one - zonal_two) / 2) ** 2))
                modal_var = float(np.sum(((one - two) / 2) ** 2))
                w = zonal_var / max(zonal_var + modal_var, 1e-300)  # the modal measurement's weight
                # v_i orthonormal: replacing the response along v_i leaves every other mode's as it was
                first += np.outer(w * (one - zonal_one), v)
                second += np.outer(w * (two - zonal_two), v)
            if progress is not None:
                progress(n + i + 1, 2 * n)
        return first, second

    def _beyond_limits(self, now: np.ndarray, poke: np.ndarray) -> bool:
        mirror = self.channels.mirror
        return any(mirror.command_limits.violations(now + sign * poke, mirror.neighbours) for sign in (1, -1))

    def update_control(self) -> None:
        """The control matrix from the interaction matrix and the loop config (zonal or modal)."""
        self.control = control_matrix(self.interaction, self.config, self.modal_fit_matrix(), self.interaction_noise)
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
    def set_reference(self, coefficients: np.ndarray) -> None:
        c = np.zeros(self.modal.n_modes)
        given = np.asarray(coefficients, float)[: self.modal.n_modes]
        c[: len(given)] = given
        self.reference = c
        self._reference_slopes = self.modal.slopes_per_wave @ c  # once per change, not per frame

    def out_of_range(self, coefficients: np.ndarray) -> str | None:
        """Why a reference (Noll, waves) is beyond what the WFS can measure, or None: a spot it asks for would
        sit outside its centroid window (half window_px from the flat-wavefront position), where the loop
        goes blind and runs away along whatever it no longer sees."""
        c = np.zeros(self.modal.n_modes)
        given = np.asarray(coefficients, float)[: self.modal.n_modes]
        c[: len(given)] = given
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
        self.channels.mirror.alive()  # a pass of the control path: a hung one lets the watchdog take the mirror
        frame = self.camera.grab()
        t_frame = time.perf_counter()
        m = self.wfs.measure(frame.pixels)
        self.last, self.last_frame = m, frame
        slopes, valid = m.stacked()
        error = np.where(valid, slopes - self.reference_slopes(), 0.0)
        rms = float(np.sqrt(np.mean(error[valid] ** 2))) if valid.any() else float("nan")
        mirror = self.channels.mirror
        held = self.channels.get("loop")
        others = self.channels.total() - held
        dropped = self.control.dropped
        limits = mirror.command_limits  # the safety limits less a DAC step: allowed after rounding
        # what a saturated step parked in the dropped modes bleeds back (a saturated step may push it again)
        held = held - DROPPED_LEAK * (dropped.T @ (dropped @ held))
        now = others + held * (1 - self.config.leak)
        wanted = now - self.config.gain * (self.control.matrix @ error)
        if limits.violations(wanted, mirror.neighbours) is None:
            self.stats.saturated_run = 0
        else:  # saturated: step towards the best command within the limits, not to a clipped one
            wanted = now + self.config.gain * (self._best_within_limits(now, others, error) - now)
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
        s.residual_rms_waves = float(wavefront_rms(self.modal.fit(error, valid)))
        s.history.append(rms)
        return rms

    def _best_within_limits(self, now: np.ndarray, others: np.ndarray, error: np.ndarray) -> np.ndarray:
        """Volts within the safety limits that minimise the predicted error |W (D (v - now) + error)|^2 of
        what the loop controls (W: all slopes, or the modes of modal control).  The mirror modes the
        loop's SVD drops may move to make room within the limits, at DROPPED_MODE_WEIGHT of the
        strongest mode's cost away from where the other channels put them (the unsaturated loop
        never moves them).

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
            self._saturated_fit = (qt if w is None else qt @ w, q[d.shape[0] :].T @ dropped, r, fit)
        qt, qd, r, fit = self._saturated_fit
        start = now - self.control.matrix @ error
        # rows of d: D (v - now) = -error; rows of dropped: their modes at those of the other channels
        target = (r @ now) - qd @ now + qd @ others - qt @ error
        return fit.solve(target, start)

    def kept_interaction(self) -> np.ndarray:
        """(2S, E) the interaction matrix with the dropped modes' columns taken out: what a dropped mode
        seems to do is (mostly) noise, so no fit may use it to move the slopes; it only ever makes room."""
        dropped = self.control.dropped
        d = np.nan_to_num(self.interaction)
        return d - (d @ dropped.T) @ dropped

    def parked(self) -> bool:
        """The mirror has sat at its safety limits for PARKED_STEPS steps with no gain in slope error (no error
        in them 1 % below the best of this saturated run before them): a fault to report (the reference asks
        for more than the mirror makes), not a steady state."""
        s = self.stats
        if s.saturated_run < PARKED_STEPS or len(s.history) < PARKED_STEPS:
            return False
        window = s.history[-PARKED_STEPS:]
        before = s.history[-min(s.saturated_run, len(s.history)) : -PARKED_STEPS]  # this saturated run's, earlier
        if not before:
            before, window = window[: PARKED_STEPS // 2], window[PARKED_STEPS // 2 :]
        # no new best: on the tests' bench a saturated loop's error hops between levels 8-25 % apart from frame
        # to frame, so one frame against another, or one half-window against the other, says nothing of a trend
        return min(window) >= min(before) * (1 - SETTLE_FRACTION)

    def restart_clock(self) -> None:
        """Forget when the last command went out (the loop starts again: no rate from the pause)."""
        self._t_last = None

    def set_gain(self, gain: float, leak: float | None = None) -> None:
        update = {"gain": gain} if leak is None else {"gain": gain, "leak": leak}
        self.config = LoopConfig.model_validate({**self.config.model_dump(), **update})

    def converge(self, max_steps: int | None = None) -> bool:
        """Step until the slope error is below converge_rms_px or has settled (True), or max_steps pass (False).

        Settled at the safety limits counts as converged: stepping on there let the saturated loop drift
        (seed 8 of bench/calibration_protocol.py fell from 0.89 to 0.03 when converge ran on until parked)."""
        c = self.config
        errors: list[float] = []
        for _ in range(max_steps or c.max_steps):
            errors.append(self.step())
            if errors[-1] < c.converge_rms_px:
                return True
            if len(errors) > SETTLE_STEPS:
                window = errors[-SETTLE_STEPS - 1 :]
                if max(window) - min(window) <= SETTLE_FRACTION * errors[-1]:
                    return True
        return False
