"""Assembling the loop and the calibration on open devices, from config.toml."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from calibration.dataset import PhaseDiversitySet

from .config import Config
from .devices import Devices
from .errors import InputError
from .loop import ClosedLoop
from .wfs import ModalReconstructor, ShackHartmann, grid_subapertures


def build_loop(devices: Devices, config: Config) -> ClosedLoop:
    """The Shack-Hartmann processing and the loop on these devices (interaction matrix not measured)."""
    cam = devices.wfs_camera
    sub = grid_subapertures(config.wfs, cam.sensor_shape)
    wfs = ShackHartmann(sub, config.wfs, saturation=float(2**cam.bit_depth - 1))
    modal = ModalReconstructor(sub, config.wfs, config.loop.reference_modes)
    return ClosedLoop(devices.channels, cam, wfs, modal, config.loop)


def build_reconstructor(config: Config, shape: tuple[int, int]) -> Callable[[PhaseDiversitySet], np.ndarray]:
    """data -> Noll coefficients (waves) of its one sample: [reconstruction] settings, with the
    calibration's modes and method."""
    from calibration.reconstruct import make_reconstructor

    c = config.calibration
    if c.method not in ("hybrid", "lbfgs"):
        raise InputError(f"calibration.method must be 'hybrid' or 'lbfgs', got {c.method!r}")
    settings = config.reconstruction.model_copy(update={"modes": c.modes, "method": c.method})
    run = make_reconstructor(settings, shape, c.pixel_scale, c.diversity)
    return lambda data: run(data.amplitudes(), 0)[0].coefficients
