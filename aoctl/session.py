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
    """data -> Noll coefficients (waves) of its one sample, by the calibration's method."""
    import torch

    from calibration.hybrid import HybridReconstructor
    from calibration.lbfgs import LbfgsReconstructor
    from calibration.network import TrainedNetwork, resolve_model_path

    c = config.calibration
    r = config.reconstruction
    lbfgs = LbfgsReconstructor(c.modes, shape=shape, pixel_scale=c.pixel_scale, dtype=getattr(torch, r.dtype))
    if c.method == "lbfgs":
        return lambda data: lbfgs.reconstruct_batch(data.amplitudes(), data.diversity, "zero")[0].coefficients
    if c.method != "hybrid":
        raise InputError(f"calibration.method must be 'hybrid' or 'lbfgs', got {c.method!r}")
    network = TrainedNetwork(resolve_model_path(r.model, c.modes))
    network.check(c.modes, c.pixel_scale, shape, c.diversity)
    hybrid = HybridReconstructor(network, lbfgs, c.pixel_scale)
    return lambda data: hybrid.reconstruct_batch(data.amplitudes(), data.diversity)[0].coefficients
