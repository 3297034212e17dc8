"""Acquiring a diversity set through the loop (Rodimkov et al. sec. 4.2): the procedure that talks to
the devices.  For each diversity alpha the loop holds reference + alpha Z_4 until it converges, the
focal exposure is set, the focal camera records M frames (the in-focus plane also at a longer
exposure, so the faint halo counts), each plane shift-and-added onto its mean position.  With
register_focal the focal camera is first measured against the mirror by tip/tilt probes, and every
frame is mapped into the models' frame.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from aoctl.core.errors import Cancelled, InputError
from aoctl.core.estimate import StrehlEstimate
from aoctl.core.optics.imaging import PhaseDiversityModel
from aoctl.core.progress import StepCallback, silent
from calibration.preprocess import background_level
from drivers.truth import BenchTruth

from .calibration_policy import exposure_factor, exposure_found
from .calibration_result import Acquisition
from .calibration_settings import CalibrationSettings
from .frame_stack import BORDER_PX, aligned_mean
from .loop import ClosedLoop
from .planning import mount_probe_reach, registration_shape_probes, shape_defocus, tilt_probes
from .registration import (
    MIN_PROBE_WAVES,
    PROBE_WAVES,
    PROBES,
    CanonicalFrames,
    FocalRegistration,
    RegistrationError,
    measure,
    probe_stroke,
    pure_probes,
)
from .run_record import Notes, RunRecorder
from .settle import grab_settled
from .shape_registration import (
    MIN_SHAPE_WAVES,
    companion_share,
    measure_by_shapes,
    registers_by_shapes,
    shape_stroke,
)
from .strehl import estimate_strehl

log = logging.getLogger("aoctl.calibration")
LONG_EXPOSURE_FACTOR = 8.0  # the in-focus plane also at this many times its exposure: the halo counts (seeds 0-9)
# registration: frames averaged per probe at the least.  The beam's wander between frames (0.2 lambda F/D
# RMS on the simulated bench) moves an M-frame mean by 0.2 / sqrt(M) lambda F/D of a probe's 2 lambda F/D:
# at M = 16 the registration's shear read 0.025 on the bench, over the 0.02 at which frames are mapped
# pixel for pixel, and the resampled frames' Strehl read 0.016 low
PROBE_FRAMES = 64
CANCELLED = "calibration cancelled; the previous reference is restored"
MODEL_SHAPE = (128, 128)  # the focal frames the models see (the shipped networks' input), at pixel_scale


def model_shape(camera, config: CalibrationSettings) -> tuple[int, int]:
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


def focus_plane(diversity) -> int:
    """The in-focus plane: the one of least |diversity|."""
    return int(np.argmin(np.abs(np.asarray(diversity))))


class DiversityAcquisition:
    """Diversity sets on open devices: the loop, the focal camera and the calibration settings."""

    def __init__(
        self,
        loop: ClosedLoop,
        focal_camera,
        config: CalibrationSettings,
        recorder: RunRecorder,
        notes: Notes | None = None,
        truth: BenchTruth | None = None,
        should_abort: Callable[[], bool] = lambda: False,
        step_progress: StepCallback = silent,
    ) -> None:
        self.loop, self.camera, self.config, self.recorder, self.truth = loop, focal_camera, config, recorder, truth
        self.notes = notes or Notes()
        self.should_abort = should_abort  # checked before every plane and probe
        self.step_progress = step_progress  # (what, done, total) of the planes and probes
        self.shape = model_shape(focal_camera, config)
        self.focus = focus_plane(config.diversity)
        self.registration: FocalRegistration | None = None
        self.canonical: CanonicalFrames | None = None
        self._exposures: dict[int, float] = {}  # plane -> last exposure found (the next search starts there)
        self._strehl_model = PhaseDiversityModel(4, 128, self.shape, config.pixel_scale)

    def strehl(self, acq: Acquisition) -> StrehlEstimate:
        """The Strehl ratio of `acq`'s in-focus plane and its uncertainty (aoctl/control/strehl.py)."""
        resampled = self.canonical is not None and not self.canonical.exact
        return estimate_strehl(acq, self.focus, self.full_scale, self._strehl_model, self.registration, resampled)

    @property
    def full_scale(self) -> float:
        return float(2**self.camera.bit_depth - 1)

    def check_abort(self) -> None:
        if self.should_abort():
            raise Cancelled(CANCELLED)

    def acquire(self, reference: np.ndarray, phase: str = "start") -> Acquisition:
        """The planes of `reference` + alpha Z_4; the loop converged on each; the reference restored after.
        `phase` names what the acquisition is for in the progress lines."""
        c = self.config
        if c.register_focal and self.registration is None:
            self.register(reference)
        frames, exposures, wfs_defocus = [], [], []
        true_strehl = long_frames = long_exposure = None
        try:
            for k, alpha in enumerate(c.diversity):
                self.check_abort()
                self.step_progress(f"{phase}: diversity planes", k, len(c.diversity))
                r = reference.copy()
                r[3] += alpha
                self.loop.set_reference(r)
                self.loop.converge()
                self._note_parked(alpha)
                wfs_defocus.append(float(self.loop.modal.coefficients(self.loop.measure())[3]))
                if c.auto_exposure:
                    self.expose(k)
                exposures.append(self.camera.settings.exposure_s)
                frames.append(np.stack([self.grab() for _ in range(c.frames_per_plane)]))
                if k == self.focus:
                    long_frames, long_exposure = self._long_exposure()
                    if self.truth is not None:
                        true_strehl = self.truth.true_strehl()
        finally:
            self.loop.set_reference(reference)
        self.step_progress(f"{phase}: diversity planes", len(c.diversity), len(c.diversity))
        if c.realisable_update:
            self.loop.converge()  # the mirror back on the reference: the base of the next update
        camera = np.stack(frames)
        full = self.full_scale
        stack = camera if self.canonical is None else self.canonical(camera, full)
        if self.canonical is not None and long_frames is not None:
            long_frames = self.canonical(long_frames, full)
        backgrounds = np.array([background_level(plane, BORDER_PX) for plane in stack])
        aligned = [aligned_mean(plane, full) for plane in stack]
        return Acquisition(
            frames=stack,
            averaged=np.stack([a for a, _ in aligned]),
            wander_px=np.stack([w for _, w in aligned]),
            camera_frames=None if self.canonical is None else camera,
            backgrounds=backgrounds,
            exposures_s=np.array(exposures),
            long_frames=long_frames,
            long_exposure_s=long_exposure,
            true_strehl=true_strehl,
            wfs_defocus=np.array(wfs_defocus),
        )

    def register(self, reference: np.ndarray) -> FocalRegistration:
        """Measure the focal camera against the mirror with the loop on `reference` plus tip/tilt probes
        (registration.py), or shape probes where the mirror makes under MIN_PROBE_WAVES of tip/tilt or makes it
        with more than COUPLED_SHARE of other shapes (shape_registration.py); the reference is restored after.
        RegistrationError if poor."""
        c = self.config
        reference = self.loop.padded(reference)  # the probes span every mode of the reference
        exposure_set = [not c.auto_exposure]
        taken = [0]
        probes = self._probes(reference)
        companion = companion_share(probes)
        by_shapes = not self.loop.mount_holds_tilt and registers_by_shapes(probes)
        if by_shapes:
            comas, shapes, signs = self._shape_probes(reference)
        what = "registering the focal camera: " + ("shape probes" if by_shapes else "tip/tilt probes")
        total = 1 + len(comas) + shapes.shape[0] * shapes.shape[1] if by_shapes else PROBES

        def image_at(delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """The focal image (a mean of frames) with the loop on the reference + `delta`, and the Noll
            coefficients j = 1..N the WFS saw there: what the mirror made."""
            self.check_abort()
            self.step_progress(what, taken[0], total)
            taken[0] += 1
            r = reference.copy()
            r[: len(delta)] += delta
            self.loop.set_reference(r)
            self.loop.converge()
            made = self.loop.modal.coefficients(self.loop.measure())
            if not exposure_set[0]:  # one exposure for every probe: the base's
                self.expose(self.focus)
                exposure_set[0] = True
            return np.mean([self.grab() for _ in range(max(c.frames_per_plane, PROBE_FRAMES))], axis=0), made

        try:
            if by_shapes:
                reg = measure_by_shapes(
                    image_at, self.camera.frame_shape, time.time(), comas, shapes, signs, shape_defocus(c.diversity),
                    c.pixel_scale,
                )  # fmt: skip
            else:

                def tilt_at(delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                    image, made = image_at(delta)
                    return image, made[1:3]

                reg = measure(tilt_at, self.camera.frame_shape, time.time(), probes)
            self.step_progress(what, total, total)
        finally:
            self.loop.set_reference(reference)
        self.loop.converge()
        reg = reg.model_copy(update={"companion_share": companion})
        self.registration = reg
        self.canonical = CanonicalFrames(reg, self.shape, c.pixel_scale)
        log.info("%s (%s)", reg.summary(), "pixel for pixel" if self.canonical.exact else "resampled")
        previous = self.recorder.previous_registration(self.notes)  # the last run's: this one is checked against it
        changed = None if previous is None else reg.differs_from(previous)
        if changed:
            self.notes.warn(f"the focal camera changed since the last calibration's registration: {changed}")
        self.recorder.registration(reg)
        return reg

    def _probes(self, reference: np.ndarray) -> list[np.ndarray]:
        """The registration's probes from `reference`: pure tip/tilt made by the tip/tilt mount where it holds
        the tilt (as large as its limits allow, up to PROBE_WAVES), else what the mirror makes of them within
        its limits.  RegistrationError naming the device when they would be under MIN_PROBE_WAVES."""
        c = self.config
        if self.loop.mount_holds_tilt:
            room = min(mount_probe_reach(self.loop))
            if room < MIN_PROBE_WAVES:
                raise RegistrationError(
                    f"focal registration: the tip/tilt mount can move the beam by at most {room:.3f} waves of tip/"
                    f"tilt within its limits ([tiptilt.limits]) from where it stands, and the probes need "
                    f"{MIN_PROBE_WAVES:g}: recentre the mount or widen its limits"
                )
            waves = min(PROBE_WAVES, room)
            log.info("registration probes of %.3f waves, made by the tip/tilt mount", waves)
            return pure_probes(waves)
        probes = tilt_probes(self.loop, reference, c.modes, PROBE_WAVES)
        least = float(np.min(probe_stroke(probes)))
        if MIN_PROBE_WAVES <= least < 0.95 * PROBE_WAVES:
            log.info("registration probes of %.3f waves: what this mirror makes of %g", least, PROBE_WAVES)
        return probes

    def _shape_probes(self, reference: np.ndarray) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
        """The shape registration's coma probes, shape probes and their planes' defocus signs (planning.py);
        RegistrationError naming the mirror where one would make under MIN_SHAPE_WAVES of its own mode."""
        comas, shapes, signs = registration_shape_probes(self.loop, reference, self.config.modes, self.config.diversity)
        least = shape_stroke(comas, shapes)
        if least < MIN_SHAPE_WAVES:
            raise RegistrationError(
                f"focal registration: this mirror has little tip/tilt of its own, and its shape probes make at most "
                f"{max(least, 0.0):.3f} waves of astigmatism or coma within its safety limits from where the loop "
                f"holds it, where they need {MIN_SHAPE_WAVES:g}. Without registration: register_focal = false, "
                "and a focal camera aligned to the WFS at calibration.pixel_scale"
            )
        log.info("registering by shapes: the mirror's tip/tilt is weak or comes with other shapes")
        return comas, shapes, signs

    def grab(self) -> np.ndarray:
        """Pixels of the next focal frame exposed after the mirror settled (aoctl.control.settle); a cancel
        is seen before every frame."""
        self.check_abort()
        self.loop.channels.mirror.alive()
        return grab_settled(self.camera, self.loop.channels.mirror)[0].pixels

    def _note_parked(self, alpha: float) -> None:
        """A warning (once per run) when the loop sits at the mirror's limits with no gain (ClosedLoop.parked)."""
        if self.loop.parked() and not any(w.startswith("mirror held") for w in self.notes.lines):
            self.notes.warn(
                f"mirror held at its safety limits with no gain in slope error (diversity {alpha:+g} waves): "
                "the references ask for more stroke than the mirror has"
            )

    def expose(self, plane: int, tries: int = 6) -> None:
        """Set the focal exposure so the brightest pixel of plane `plane` sits near TARGET_PEAK of full
        scale (calibration_policy.exposure_factor): a bright spot is not saturated, a spread one is not
        lost in the quantisation."""
        c = self.config
        full = self.full_scale
        exposure = self._exposures.get(plane, self.camera.settings.exposure_s)
        for _ in range(tries):
            exposure = float(np.clip(exposure, c.min_exposure_s, c.max_exposure_s))
            self.camera.configure(exposure_s=exposure)
            pixels = self.grab()
            factor = exposure_factor(float(pixels.max()), float(pixels.max()) - background_level(pixels, BORDER_PX),
                                     full)  # fmt: skip
            if exposure_found(factor, exposure, c.max_exposure_s):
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
            return np.stack([self.grab() for _ in range(c.frames_per_plane)]), long_exposure
        finally:
            self.camera.configure(exposure_s=short)
