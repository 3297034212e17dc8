"""Assembling the loop and the calibration on open devices, from config.toml.

One code path for `aoctl calibrate` in-process and for the daemon's calibrate job.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

from calibration.dataset import PhaseDiversitySet
from calibration.settings import ReconstructionOptions

from .config import Config
from .control.calibrate import (
    Calibration,
    CalibrationResult,
    FocalEstimate,
    IterationResult,
    model_shape,
    new_run_dir,
    write_config,
)
from .control.loop import ClosedLoop
from .control.tiptilt import TipTiltServo
from .control.wfs import ModalReconstructor, ShackHartmann, grid_subapertures
from .control.wfs_pupil import find_pupil
from .core.errors import InputError
from .core.progress import StepCallback, silent
from .devices import Devices

log = logging.getLogger("aoctl.calibration")


def build_loop(devices: Devices, config: Config) -> ClosedLoop:
    """The Shack-Hartmann processing and the loop on these devices (interaction matrix not measured)."""
    cam = devices.wfs_camera
    shape = cam.frame_shape
    if config.wfs.find_pupil:
        pupil = find_pupil(cam.grab().pixels, config.wfs)
        log.info("%s", pupil.summary())
        sub = grid_subapertures(config.wfs, shape, pupil.centre_px, pupil.lenslet_px)
    else:
        sub = grid_subapertures(config.wfs, shape)
    wfs = ShackHartmann(sub, config.wfs, saturation=float(2**cam.bit_depth - 1))
    modal = ModalReconstructor(sub, config.wfs, config.loop.reference_modes)
    servo = None if devices.tiptilt is None else TipTiltServo(devices.tiptilt, config.tiptilt)
    return ClosedLoop(devices.channels, cam, wfs, modal, config.loop, servo)


def focal_model_shape(devices: Devices, config: Config) -> tuple[int, int]:
    """The focal frame shape the calibration's models see on these devices (control.calibrate.model_shape)."""
    return model_shape(devices.focal_camera, config.calibration)


def build_reconstructor(config: Config, shape: tuple[int, int]) -> Callable[[PhaseDiversitySet], FocalEstimate]:
    """data -> the reconstruction of its one sample (coefficients, warnings, each plane's position):
    [reconstruction] settings, with the calibration's modes and method."""
    from calibration.quality import excess, plane_quality, warnings
    from calibration.reconstruct import make_reconstructor, objective_kind, prepared_input

    c = config.calibration
    settings = ReconstructionOptions.of(config.reconstruction, modes=c.modes, method=c.method)
    run = make_reconstructor(settings, shape, c.pixel_scale, c.diversity)

    def reconstruct(data: PhaseDiversitySet) -> FocalEstimate:
        inputs, notes = prepared_input(data, objective_kind(settings, data))
        result = run(inputs, 0)[0]
        said = (*notes[0], *warnings(result, data.diversity))
        planes = plane_quality(result)
        unexplained = None if planes is None else tuple(excess(p) for p in planes)
        return FocalEstimate(result.coefficients, said, result.shift_px, unexplained)

    return reconstruct


def calibration_config(config: Config) -> Config:
    """`config` checked for a calibration: at most the reference's modes; without register_focal the simulated
    camera must have the calibration's pixel scale (with it, the scale is measured)."""
    c = config.calibration
    if c.modes > config.loop.reference_modes:
        raise InputError(
            f"calibration.modes {c.modes} is more than the loop's reference holds ({config.loop.reference_modes} "
            "Noll modes, [loop] reference_modes): a calibration corrects at most those; raise reference_modes "
            "above the calibration's modes"
        )
    if not c.register_focal and config.focal_camera.driver == "sim" and config.sim.focal.pixel_scale != c.pixel_scale:
        raise InputError(
            f"calibration.pixel_scale {c.pixel_scale} differs from the simulated camera's "
            f"{config.sim.focal.pixel_scale} lambda F/D per pixel"
        )
    return config


def run_calibration(
    devices: Devices,
    loop: ClosedLoop,
    config: Config,
    reconstruct: Callable[[PhaseDiversitySet], FocalEstimate],
    progress: Callable[[IterationResult], None] | None = None,
    should_abort: Callable[[], bool] | None = None,
    step_progress: StepCallback | None = None,
) -> tuple[CalibrationResult, list[Path]]:
    """A calibration run in a new run directory (config, frames, numbers, report) on a closed loop; `progress`
    gets each iteration's result, `step_progress` the steps within one (diversity planes, reconstruction)."""
    from .control.report import write_report

    settings = calibration_config(config).calibration
    run_dir = new_run_dir(settings.run_root)
    write_config(run_dir, config)
    cal = Calibration(
        loop,
        devices.focal_camera,
        reconstruct,
        settings,
        run_dir,
        truth=devices.truth,
        should_abort=should_abort or (lambda: False),
        step_progress=step_progress or silent,
    )
    try:
        result = cal.run(progress=progress)
    except BaseException as error:
        if (run_dir / "ended.json").exists():
            error.add_note(f"the run's record: {run_dir} (aoctl report {run_dir})")
        raise
    if step_progress is not None:
        step_progress("writing the report", 0, 1)
    plots = write_report(run_dir)
    if step_progress is not None:
        step_progress("writing the report", 1, 1)
    return result, plots
