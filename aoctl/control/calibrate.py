"""NCPA calibration (Rodimkov et al. sec. 4.2): DM-made phase diversity, hybrid reconstruction, reference update.

Iteration k: for each diversity alpha the loop holds reference + alpha Z_4 until it
converges, the focal camera records M frames, averaged; the hybrid method reconstructs the
focus-path wavefront; the reference moves against the estimate (times the gain); the
Strehl ratio is measured from the in-focus image of the next acquisition (with a longer
exposure of it, so that the faint halo counts).  An update that
lowers the Strehl below the best by more than `reject_worse` (a failed estimate) is undone:
the best reference is restored and measured again, and the next step's gain is halved.  The
best reference is kept; on any failure or abort the reference that was there before is
restored (and the loop converged on it) before the error goes up.
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from aoctl.errors import InputError
from aoctl.files import atomic_write
from aoctl.optics.imaging import PhaseDiversityModel
from aoctl.optics.metrics import strehl_from_image, wavefront_rms
from aoctl.progress import StepCallback, silent
from calibration.dataset import PhaseDiversitySet
from calibration.preprocess import background_level
from drivers.truth import BenchTruth

from .calibration_settings import CalibrationConfig
from .diversity_check import DiversityCheck, measure_diversity
from .frame_stack import aligned_mean, aligned_saturated_mean, centroid_px
from .loop import ClosedLoop
from .planning import realisable
from .registration import PROBES, CanonicalFrames, FocalRegistration, RegistrationError, measure
from .settle import grab_settled

log = logging.getLogger("aoctl.calibration")
BORDER_PX = 4  # the focal frame's background: the median of its outer 4 pixels (calibration.preprocess)
# Tuned on the simulated bench's seeds 0-9 (docs/decisions.md):
TARGET_PEAK = 0.6  # auto-exposure: the brightest pixel at this share of full scale
LONG_EXPOSURE_FACTOR = 8.0  # the in-focus plane also at this many times its exposure: the halo counts
# registration: frames averaged per probe at the least.  The beam's wander between frames (0.2 lambda F/D
# RMS on the simulated bench) moves an M-frame mean by 0.2 / sqrt(M) lambda F/D of a probe's 2 lambda F/D:
# at M = 16 the registration's shear read 0.025 on the bench, over the 0.02 at which frames are mapped
# pixel for pixel, and the resampled frames' Strehl read 0.016 low
PROBE_FRAMES = 64
CONVERGED_STREHL_CHANGE = 0.002  # stop_when_converged: a Strehl change below this between iterations
MODEL_SHAPE = (128, 128)  # the focal frames the models see (the shipped networks' input), at pixel_scale

__all__ = ["CalibrationAborted", "CalibrationConfig", "CalibrationResult", "IterationResult", "RegistrationError"]


class CalibrationAborted(Exception):
    """The run was asked to stop; the previous reference has been restored."""


# the longest a reconstruction may keep the HV controller's heartbeat going without renewing its lease
# (drivers/heartbeat.py): one that hangs longer leaves the mirror to the controller's watchdog
RECONSTRUCTION_LEASE_S = 600.0
POINTING_TESTED_LD = 1.0  # planes this far (lambda F/D) from their mean position are reconstructed as co-pointed


@dataclass(frozen=True)
class FocalEstimate:
    """What the reconstruction of one diversity set gives the calibration."""

    coefficients: np.ndarray  # Noll, waves
    warnings: tuple[str, ...] = ()  # what the reconstruction noticed (masked pixels, poor matches, ...)
    shift_px: np.ndarray | None = None  # (K, 2) each plane's fitted spot position (rows, cols), pixels


class IterationResult(BaseModel):
    model_config = ConfigDict(extra="forbid")

    iteration: int
    strehl: float = Field(description="estimated from the in-focus image, after this iteration's update")
    residual_rms: float = Field(description="RMS (waves) of the focus wavefront estimated after the update")
    coefficients: list[float] = Field(description="that estimate, Noll, waves")
    reference: list[float] = Field(description="the reference after this iteration, Noll, waves")
    seconds: float
    true_strehl: float | None = None
    rejected: bool = Field(
        False, description="the update lowered the Strehl: the best reference was restored and measured again"
    )
    rejected_strehl: float | None = Field(None, description="where rejected: the Strehl the undone update gave")
    plane_shift_px: list[list[float]] | None = Field(
        None, description="each plane's fitted spot position (rows, cols) pixels from the frame's centre"
    )
    wander_px: float | None = Field(
        None, description="RMS distance (pixels) of single frames from their plane's mean position (beam wander)"
    )


class CalibrationResult(BaseModel):
    model_config = ConfigDict(extra="forbid")

    initial_strehl: float
    initial_true_strehl: float | None = None
    iterations: list[IterationResult]
    reference: list[float]
    best_iteration: int
    final_strehl: float | None = Field(
        None,
        description="the reference left on the loop (best_iteration's) measured once more after the last "
        "iteration: a fresh measurement, not the best of the noisy estimates that chose it",
    )
    final_true_strehl: float | None = Field(None, description="simulated bench only: the true Strehl then")
    run_dir: str
    fitting_limit_strehl: float | None = Field(
        None,
        description="simulated bench only: the best Strehl of a least-squares mirror fit within the safety limits "
        "(holding the focal spot where it is when hold_pointing is set)",
    )
    fitting_limit_unlimited_strehl: float | None = Field(None, description="the same fit without the limits")
    truth_available: bool = Field(
        False,
        description="whether the devices offered a truth (drivers.truth: a simulator): without it, true_strehl "
        "and the fitting limits are absent because nothing can know them, not because they were lost",
    )
    registration: FocalRegistration | None = Field(
        None, description="the focal camera against the mirror, as measured at the start (register_focal)"
    )
    diversity_check: DiversityCheck | None = Field(
        None, description="the diversity the focal camera saw at the start, measured from its planes"
    )
    warnings: list[str] = Field(default_factory=list, description="what the run noticed and a person should know")

    def best_measured(self) -> tuple[float, float | None]:
        """The Strehl, estimated and true, that best_iteration measured (what chose it)."""
        if self.best_iteration == 0:
            return self.initial_strehl, self.initial_true_strehl
        best = next(i for i in self.iterations if i.iteration == self.best_iteration)
        return best.strehl, best.true_strehl

    def left_on_loop(self) -> tuple[float, float | None]:
        """The Strehl, estimated and true, of the reference the run left on the loop: its final measurement
        (a run made before there was one: what its best iteration measured)."""
        if self.final_strehl is not None:
            return self.final_strehl, self.final_true_strehl
        return self.best_measured()


class Acquisition(BaseModel):
    """One set of planes: averaged frames (K, H, W) in ADU and the individual ones, in the models' frame."""

    model_config = ConfigDict(arbitrary_types_allowed=True)

    frames: np.ndarray  # (K, M, H, W) as the models see them (canonical, MODEL_SHAPE with register_focal)
    averaged: np.ndarray  # (K, H, W) each plane's frames moved onto their mean position and averaged
    wander_px: np.ndarray  # (K, M, 2) each frame's centroid from its plane's mean, (rows, cols) pixels
    camera_frames: np.ndarray | None = None  # (K, M, H', W') as the camera took them, where they differ
    backgrounds: np.ndarray  # (K,) ADU, per plane
    exposures_s: np.ndarray  # (K,) the focal exposure of each plane
    long_frames: np.ndarray | None = None  # (M, H, W) the in-focus plane at long_exposure_s
    long_exposure_s: float | None = None
    true_strehl: float | None = None  # the truth's (a simulator), while the in-focus frames were taken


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


@dataclass
class _Measured:
    strehl: float
    true_strehl: float | None


@dataclass
class _RunState:
    reference: np.ndarray  # on the loop now, Noll waves
    estimate: np.ndarray  # of the focus wavefront at that reference, Noll waves
    best: BestSoFar
    damping: float = 1.0  # halved after each rejected update, back to 1 after an accepted one


class Calibration:
    """One calibration run on open devices (the simulated bench or the lab)."""

    def __init__(
        self,
        loop: ClosedLoop,
        focal_camera,
        reconstruct: Callable[[PhaseDiversitySet], np.ndarray],
        config: CalibrationConfig,
        run_dir: Path,
        truth: BenchTruth | None = None,
    ) -> None:
        self.loop, self.camera, self.reconstruct, self.config = loop, focal_camera, reconstruct, config
        self.run_dir = Path(run_dir)
        self.truth = truth  # a simulator's truth (drivers.truth), None on hardware
        self.shape = model_shape(focal_camera, config)
        self._strehl_model = PhaseDiversityModel(4, 128, self.shape, config.pixel_scale)
        self.registration: FocalRegistration | None = None
        self.diversity_check: DiversityCheck | None = None
        self._canonical: CanonicalFrames | None = None
        self.focus = int(np.argmin(np.abs(np.asarray(config.diversity))))  # the in-focus plane
        self._exposures: dict[int, float] = {}  # plane -> last exposure found (the next search starts there)
        self.should_abort: Callable[[], bool] = lambda: False  # checked before every plane and iteration
        self.step_progress: StepCallback = silent  # (what, done, total) of the steps within an iteration
        self._phase = "start"  # what the acquisition under way is for, as progress names it
        self.warnings: list[str] = []
        self._warned: set[str] = set()
        self.plane_shift_px: np.ndarray | None = None

    # --- steps -------------------------------------------------------------------------
    def acquire(self, reference: np.ndarray) -> Acquisition:
        """The planes of `reference` + alpha Z_4; the loop converged on each; the reference restored after."""
        c = self.config
        if c.register_focal and self.registration is None:
            self.register(reference)
        frames, exposures = [], []
        true_strehl = long_frames = long_exposure = None
        try:
            for k, alpha in enumerate(c.diversity):
                self._check_abort()
                self.step_progress(f"{self._phase}: diversity planes", k, len(c.diversity))
                r = reference.copy()
                r[3] += alpha
                self.loop.set_reference(r)
                self.loop.converge()
                self._note_parked(alpha)
                if c.auto_exposure:
                    self._expose(k)
                exposures.append(self.camera.settings.exposure_s)
                frames.append(np.stack([self._grab() for _ in range(c.frames_per_plane)]))
                if k == self.focus:
                    long_frames, long_exposure = self._long_exposure()
                    if self.truth is not None:
                        true_strehl = self.truth.true_strehl()
        finally:
            self.loop.set_reference(reference)
        self.step_progress(f"{self._phase}: diversity planes", len(c.diversity), len(c.diversity))
        if c.realisable_update:
            self.loop.converge()  # the mirror back on the reference: the base of the next update
        camera = np.stack(frames)
        full = float(2**self.camera.bit_depth - 1)
        stack = camera if self._canonical is None else self._canonical(camera, full)
        if self._canonical is not None and long_frames is not None:
            long_frames = self._canonical(long_frames, full)
        backgrounds = np.array([background_level(plane, BORDER_PX) for plane in stack])
        aligned = [aligned_mean(plane, full) for plane in stack]
        return Acquisition(
            frames=stack,
            averaged=np.stack([a for a, _ in aligned]),
            wander_px=np.stack([w for _, w in aligned]),
            camera_frames=None if self._canonical is None else camera,
            backgrounds=backgrounds,
            exposures_s=np.array(exposures),
            long_frames=long_frames,
            long_exposure_s=long_exposure,
            true_strehl=true_strehl,
        )

    def register(self, reference: np.ndarray) -> FocalRegistration:
        """Measure the focal camera against the mirror (aoctl/control/registration.py) with the loop on
        `reference` plus tip/tilt probes; the reference is restored after.  RegistrationError if poor."""
        c = self.config
        exposure_set = [not c.auto_exposure]
        probes = [0]

        def image_at(delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            self._check_abort()
            self.step_progress("registering the focal camera: tip/tilt probes", probes[0], PROBES)
            probes[0] += 1
            r = reference.copy()
            r[:3] += delta
            self.loop.set_reference(r)
            self.loop.converge()
            tilt = self.loop.modal.coefficients(self.loop.measure())[1:3]  # what the mirror made, as the WFS sees
            if not exposure_set[0]:  # one exposure for every probe: the base's
                self._expose(self.focus)
                exposure_set[0] = True
            return np.mean([self._grab() for _ in range(max(c.frames_per_plane, PROBE_FRAMES))], axis=0), tilt

        try:
            frame_shape = self.camera.frame_shape
            reg = measure(image_at, frame_shape, time.time())
            self.step_progress("registering the focal camera: tip/tilt probes", PROBES, PROBES)
        finally:
            self.loop.set_reference(reference)
        self.loop.converge()
        self.registration = reg
        self._canonical = CanonicalFrames(reg, self.shape, c.pixel_scale)
        log.info("%s (%s)", reg.summary(), "pixel for pixel" if self._canonical.exact else "resampled")
        cache = Path(c.run_root) / "registration.json"  # the last run's: this one is checked against it
        previous = self._read_registration(cache)
        changed = None if previous is None else reg.differs_from(previous)
        if changed:
            self._warn(f"the focal camera changed since the last calibration's registration: {changed}")
        doc = reg.model_dump_json(indent=2).encode()
        for path in (self.run_dir / "registration.json", cache):
            atomic_write(path, lambda f: f.write(doc))
        return reg

    def _read_registration(self, path: Path) -> FocalRegistration | None:
        if not path.exists():
            return None
        try:
            return FocalRegistration.model_validate_json(path.read_bytes())
        except (OSError, ValueError) as e:
            self._warn(f"{path}: unreadable ({str(e).splitlines()[0]}); measured afresh, not compared")
            return None

    def _grab(self) -> np.ndarray:
        """Pixels of the next focal frame exposed after the mirror settled (aoctl.control.settle)."""
        self.loop.channels.mirror.alive()
        return grab_settled(self.camera, self.loop.channels.mirror)[0].pixels

    def _warn(self, line: str) -> None:
        log.warning("%s", line)
        self.warnings.append(line)

    def _warn_once(self, line: str) -> None:
        """A warning kept once per kind (the line with its numbers left out): the same thing seen again in
        a later iteration is logged at debug level only."""
        kind = re.sub(r"\d[\d.e+-]*", "#", line)
        if kind in self._warned:
            log.debug("%s", line)
            return
        self._warned.add(kind)
        self._warn(line)

    def _note_parked(self, alpha: float) -> None:
        """A warning (once per run) when the loop sits at the mirror's limits with no gain (ClosedLoop.parked)."""
        if self.loop.parked() and not any(w.startswith("mirror held") for w in self.warnings):
            self._warn(
                f"mirror held at its safety limits with no gain in slope error (diversity {alpha:+g} waves): "
                "the references ask for more stroke than the mirror has"
            )

    def _expose(self, plane: int, tries: int = 6) -> None:
        """Set the focal exposure so the brightest pixel of plane `plane` sits near TARGET_PEAK of full
        scale: a bright spot is not saturated, a spread one is not lost in the quantisation."""
        c = self.config
        full = float(2**self.camera.bit_depth - 1)
        exposure = self._exposures.get(plane, self.camera.settings.exposure_s)
        for _ in range(tries):
            exposure = float(np.clip(exposure, c.min_exposure_s, c.max_exposure_s))
            self.camera.configure(exposure_s=exposure)
            pixels = self._grab()
            peak = float(pixels.max()) - background_level(pixels, BORDER_PX)
            if pixels.max() >= full:
                factor = 0.3  # saturated: the peak says nothing about how much
            elif peak <= 0:
                factor = 10.0
            else:
                factor = TARGET_PEAK * full / peak
            if 0.8 < factor < 1.25 or (factor > 1 and exposure >= c.max_exposure_s):
                break
            exposure *= float(np.clip(factor, 0.1, 10.0))
        self._exposures[plane] = self.camera.settings.exposure_s

    def _long_exposure(self) -> tuple[np.ndarray | None, float | None]:
        """Frames of the in-focus plane at LONG_EXPOSURE_FACTOR x its exposure (None where the camera cannot
        make it twice as long), then the exposure put back."""
        c = self.config
        short = self.camera.settings.exposure_s
        self.camera.configure(exposure_s=min(short * LONG_EXPOSURE_FACTOR, c.max_exposure_s))
        try:
            long_exposure = self.camera.settings.exposure_s
            if long_exposure < 2 * short:
                return None, None
            return np.stack([self._grab() for _ in range(c.frames_per_plane)]), long_exposure
        finally:
            self.camera.configure(exposure_s=short)

    def focus_image(self, acq: Acquisition) -> np.ndarray:
        """The in-focus plane, background off, in ADU at its exposure: where a long exposure was taken,
        its unsaturated pixels (scaled), so the faint halo is measured; the short frames elsewhere."""
        short = acq.averaged[self.focus] - acq.backgrounds[self.focus]
        if acq.long_frames is None:
            return short
        long = acq.long_frames.astype(float)
        full = float(2**self.camera.bit_depth - 1)
        ratio = acq.long_exposure_s / acq.exposures_s[self.focus]
        background = background_level(long, BORDER_PX)
        # moved onto the short frames' position (theirs clipped as a long exposure clips, so the centroids
        # compare like with like): a halo blurred or moved by the beam's wander would count the core's
        # light again beside the short frames' core, or miss it
        target = centroid_px(np.clip(short * ratio + background, None, full))
        mean, saturated = aligned_saturated_mean(long, full, target)
        scaled = (mean - background) / ratio
        return np.where(saturated, short, scaled)

    def check_diversity(self, acq: Acquisition, estimate: np.ndarray) -> DiversityCheck | None:
        """Measure the diversity the focal camera saw on `acq` (aoctl/control/diversity_check.py); a warning
        when it is off the configured one.  The result keeps it."""
        c = self.config
        model = PhaseDiversityModel(c.modes, 128, self.shape, c.pixel_scale)
        images = acq.averaged - acq.backgrounds[:, None, None]
        try:
            check = measure_diversity(images, np.asarray(c.diversity), estimate, model)
        except ValueError as e:
            self._warn(f"the diversity could not be measured: {e}")
            return None
        self.diversity_check = check
        if check is not None:
            log.info("%s", check.summary())
            if not check.within_tolerance:
                self._warn(
                    f"{check.summary()}: the focal camera's pupil is not the WFS's view of the mirror (a relay "
                    "magnification or a stop); the registered pixel scale is off by about as much, and the "
                    "reconstruction assumes the configured diversity: check the focal path's relay optics"
                )
        return check

    def strehl(self, acq: Acquisition) -> float:
        return strehl_from_image(self.focus_image(acq), self._strehl_model)

    def estimate(self, acq: Acquisition) -> np.ndarray:
        """The focus wavefront's Noll coefficients (waves) from `acq`; the reconstruction's warnings and
        each plane's position are kept (`warnings`, `plane_shift_px`)."""
        c = self.config
        data = PhaseDiversitySet(
            images=acq.averaged[None],
            diversity=np.asarray(c.diversity),
            pixel_scale=c.pixel_scale,
            kind="intensity",
            saturation=float(2**self.camera.bit_depth - 1),
        )
        with self.loop.holding(RECONSTRUCTION_LEASE_S):  # the mirror keeps the last command meanwhile
            out = self.reconstruct(data)
        for line in out.warnings:
            self._warn_once(f"focal reconstruction: {line}")
        self.plane_shift_px = out.shift_px
        if out.shift_px is not None:
            apart = np.linalg.norm(out.shift_px - out.shift_px.mean(axis=0), axis=1).max() * c.pixel_scale
            if apart > POINTING_TESTED_LD:
                self._warn_once(
                    f"the diversity planes lie up to {apart:.2f} lambda F/D from their mean position, beyond the "
                    f"{POINTING_TESTED_LD:g} the reconstruction is tested for: the beam moves between the planes"
                )
        return out.coefficients

    # --- the run -----------------------------------------------------------------------
    def run(self, progress: Callable[[IterationResult], None] | None = None) -> CalibrationResult:
        """Iterate; the best reference stays on the loop.  On any error or abort the reference that
        was there before is restored (and the loop converged on it) before the error goes up."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        initial = self.loop.reference.copy()
        try:
            first, state, results = self._iterate(initial, progress)
            self._phase = f"final measurement (iteration {state.best.iteration}'s reference)"
            final = self.acquire(state.best.reference)  # leaves the loop converged on it
            self._save_frames("final", final)
            final_strehl = self.strehl(final)
        except BaseException as error:
            self._restore(initial, error)
            raise
        result = CalibrationResult(
            initial_strehl=first.strehl,
            initial_true_strehl=first.true_strehl,
            iterations=results,
            reference=state.best.reference.tolist(),
            best_iteration=state.best.iteration,
            final_strehl=final_strehl,
            final_true_strehl=final.true_strehl,
            run_dir=str(self.run_dir),
            fitting_limit_strehl=self._fitting_limit(within_limits=True),
            fitting_limit_unlimited_strehl=self._fitting_limit(within_limits=False),
            truth_available=self.truth is not None,
            registration=self.registration,
            diversity_check=self.diversity_check,
            warnings=self.warnings,
        )
        atomic_write(self.run_dir / "result.json", lambda f: f.write(result.model_dump_json(indent=2).encode()))
        return result

    def _iterate(
        self, initial: np.ndarray, progress: Callable[[IterationResult], None] | None
    ) -> tuple[_Measured, _RunState, list[IterationResult]]:
        c = self.config
        self._phase = "start"
        acq = self.acquire(initial)
        self._save_frames("iteration_00", acq)
        first = _Measured(self.strehl(acq), acq.true_strehl)
        state = _RunState(initial.copy(), self.estimate(acq), BestSoFar(first.strehl, 0, initial.copy()))
        self.check_diversity(acq, state.estimate)
        results: list[IterationResult] = []
        for k in range(1, c.iterations + 1):
            self._check_abort()
            item = self.iteration(k, state, initial)
            results.append(item)
            with (self.run_dir / "iterations.jsonl").open("a") as f:
                f.write(item.model_dump_json() + "\n")
            if progress is not None:
                progress(item)
            if c.stop_when_converged and len(results) > 1:
                if abs(results[-1].strehl - results[-2].strehl) < CONVERGED_STREHL_CHANGE:
                    break
        return first, state, results

    def iteration(self, k: int, state: _RunState, initial: np.ndarray) -> IterationResult:
        """Move the reference against the estimate, measure, keep or undo (`accepts`), estimate again."""
        t0 = time.perf_counter()
        reference = self.next_reference(k, state, initial)
        self._phase = f"iteration {k}"
        acq = self.acquire(reference)
        self._save_frames(f"iteration_{k:02d}", acq)
        strehl = self.strehl(acq)
        rejected = not state.best.accepts(strehl, self.config.reject_worse)
        rejected_strehl = strehl if rejected else None
        if rejected:  # a failed estimate made it worse: back to the best reference, measured afresh
            reference = state.best.reference.copy()
            self._phase = f"iteration {k}: rejected, the best reference again"
            acq = self.acquire(reference)
            self._save_frames(f"iteration_{k:02d}_rejected_retry", acq)
            strehl = self.strehl(acq)
        state.damping = 0.5 * state.damping if rejected else 1.0
        self.loop.set_reference(reference)
        state.reference = reference
        state.estimate = self.estimate(acq)
        state.best.offer(strehl, k, reference)
        return IterationResult(
            iteration=k,
            strehl=strehl,
            residual_rms=float(wavefront_rms(state.estimate)),
            coefficients=state.estimate.tolist(),
            reference=reference.tolist(),
            seconds=time.perf_counter() - t0,
            true_strehl=acq.true_strehl,
            rejected=rejected,
            rejected_strehl=rejected_strehl,
            plane_shift_px=None if self.plane_shift_px is None else self.plane_shift_px.tolist(),
            wander_px=float(np.sqrt(np.mean(np.sum(acq.wander_px**2, axis=-1)))),
        )

    def next_reference(self, k: int, state: _RunState, initial: np.ndarray) -> np.ndarray:
        """The reference of iteration k: the last one moved by -gain x the estimate in Noll 4..modes (as far
        as the mirror can make it with realisable_update, keeping the finer modes and the pointing)."""
        c = self.config
        g = state.damping * (c.gain if k == 1 or c.later_gain is None else c.later_gain)
        change = np.zeros_like(state.reference)
        change[: c.modes] = -g * state.estimate[: c.modes]
        if c.realisable_update:
            pointing = initial[1:3] if c.hold_pointing else None
            change = realisable(self.loop, change, c.modes, fine=initial[c.modes :], pointing=pointing)
        reference = state.reference + change
        if not c.realisable_update:
            reference[:3] = 0.0
        return reference

    def _restore(self, initial: np.ndarray, error: BaseException) -> None:
        """Put the previous reference back after `error`; a failure here is logged and noted on `error`,
        never raised in its place."""
        try:
            self.loop.set_reference(initial)
            self.loop.converge()
        except Exception as failure:  # noqa: BLE001 - the original error is the one to report
            log.error("after %s, restoring the previous reference failed too: %s", error, failure)
            error.add_note(f"restoring the previous reference failed too: {failure}")

    def _fitting_limit(self, within_limits: bool) -> float | None:
        """The truth's best Strehl for this mirror (None on hardware): within the safety limits, or not;
        with the focal spot held where it is when hold_pointing is set, as the calibration holds it."""
        if self.truth is None:
            return None
        mirror = self.loop.channels.mirror
        free = not self.config.hold_pointing
        if within_limits:
            return self.truth.fitting_limit_strehl(mirror.limits, mirror.neighbours, free)
        return self.truth.fitting_limit_strehl(None, None, free)

    def _check_abort(self) -> None:
        if self.should_abort():
            raise CalibrationAborted("calibration aborted")

    def _save_frames(self, name: str, acq: Acquisition) -> None:
        path = self.run_dir / "frames" / f"{name}.npz"
        diversity = np.asarray(self.config.diversity)
        atomic_write(
            path,
            lambda f: np.savez_compressed(
                f,
                frames=acq.frames,
                **({} if acq.camera_frames is None else {"camera_frames": acq.camera_frames}),
                diversity=diversity,
                exposures_s=acq.exposures_s,
                **({} if acq.long_frames is None else {"long_frames": acq.long_frames}),
                long_exposure_s=np.nan if acq.long_exposure_s is None else acq.long_exposure_s,
            ),
        )


def model_shape(camera, config: CalibrationConfig) -> tuple[int, int]:
    """The focal frame the models see: MODEL_SHAPE with register_focal (frames are resampled into it), else
    the camera's own frames, which must then be that shape."""
    if config.register_focal:
        return MODEL_SHAPE
    shape = camera.frame_shape
    if shape != MODEL_SHAPE:
        raise InputError(
            f"the focal camera delivers {shape[0]} x {shape[1]} frames; without calibration.register_focal the "
            f"models need {MODEL_SHAPE[0]} x {MODEL_SHAPE[1]} (set an ROI, or register_focal = true)"
        )
    return shape


def new_run_dir(root: str | Path) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    base = Path(root) / stamp
    path, n = base, 1
    while path.exists():
        path = base.with_name(f"{stamp}-{n}")
        n += 1
    path.mkdir(parents=True)
    return path


def write_config(run_dir: Path, config) -> None:
    atomic_write(
        run_dir / "config.json", lambda f: f.write(json.dumps(config.model_dump(mode="json"), indent=2).encode())
    )
