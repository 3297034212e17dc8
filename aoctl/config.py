"""The configuration file (config.toml): pydantic models, loading and defaults.

Unknown keys are refused so a typo never silently falls back to a default.
"""

from __future__ import annotations

import os
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from drivers.camera import CameraSettings
from drivers.mirror import ElectrodeLayout
from drivers.safety import SafetyLimits
from sim.settings import BenchSettings

from .calibration_settings import CalibrationConfig
from .config_file import config_document
from .daemon.settings import DaemonConfig
from .errors import InputError, describe_validation_error
from .loop import LoopConfig
from .wfs import WfsGeometry


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ReconstructionConfig(_Section):
    """Defaults of `aoctl reconstruct` and of the calibration's reconstruction step."""

    modes: int = Field(25, ge=4, le=1000, description="Noll modes j = 1..modes (piston/tilt reported 0)")
    method: Literal["lbfgs", "nn", "hybrid"] = "lbfgs"
    objective: Literal["auto", "frames", "ncc"] = Field(
        "auto",
        description="frames: model the recorded frames (flux, background, position, masks, noise); "
        "ncc: the paper's NCC of preprocessed amplitudes; auto: frames for intensities, ncc for amplitudes",
    )
    init: Literal["zero", "random"] = "zero"
    starts: int = Field(1, ge=1, le=1000)
    shared_shift: bool = Field(True, description="one focal shift for all planes (False: the paper's per plane)")
    pupil_pixels: int | None = Field(None, ge=16, le=4096, description="model sampling; None: by mode count")
    method_fourier: Literal["mft", "fft"] = "mft"
    dtype: Literal["float32", "float64"] = "float32"
    device: str = "cpu"
    max_iter: int = Field(500, ge=1)
    seed: int = Field(0, ge=0)
    model: str | None = Field(None, description="nn/hybrid network: a shipped name or a .pt path; None: by modes")
    fallback_starts: int = Field(
        6, ge=0, le=100, description="hybrid: extra starts where the network's start fits poorly"
    )


class DatasetConfig(_Section):
    """Defaults of `aoctl dataset generate` (the paper protocol)."""

    pupil_pixels: int = Field(512, ge=16, le=4096, description="finer than any reconstruction model")
    size: int = Field(128, ge=8, le=4096)
    pixel_scale: float = Field(0.25, gt=0, description="lambda F/D per pixel")
    diversity: tuple[float, ...] = (-0.5, 0.0, 0.5)


class MirrorConfig(_Section):
    """[mirror]: which driver, its options, the electrode layout and the safety limits."""

    driver: str = Field("sim", description="sim | hv-serial | hv-usb | an 'aoctl.mirrors' entry point")
    options: dict = Field(default_factory=dict, description="driver options (drivers/hv_controller.py)")
    layout: ElectrodeLayout = ElectrodeLayout()
    safety: SafetyLimits = SafetyLimits()
    command_log: str | None = Field(None, description="JSON-lines file of every applied vector")


class CameraConfig(_Section):
    """[wfs_camera] / [focal_camera]: driver, its options, and the starting camera settings."""

    driver: str = Field("sim", description="sim | opencv | replay | genicam | an 'aoctl.cameras' entry point")
    options: dict = Field(default_factory=dict)
    settings: CameraSettings = CameraSettings()


class Config(_Section):
    allow_simulated_with_real: bool = Field(
        False, description="open simulated devices beside real ones (status and telemetry say which)"
    )
    wfs: WfsGeometry = WfsGeometry()
    loop: LoopConfig = LoopConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    reconstruction: ReconstructionConfig = ReconstructionConfig()
    dataset: DatasetConfig = DatasetConfig()
    mirror: MirrorConfig = MirrorConfig()
    wfs_camera: CameraConfig = CameraConfig()
    focal_camera: CameraConfig = CameraConfig()
    sim: BenchSettings = BenchSettings()
    daemon: DaemonConfig = DaemonConfig()


def load_config(path: str | os.PathLike | None = None) -> Config:
    """`path`, else $AOCTL_CONFIG, else the built-in defaults (which the shipped config.toml repeats)."""
    p, raw = config_document(path)
    if p is None:
        return Config()
    try:
        return Config.model_validate(raw)
    except ValidationError as e:
        raise InputError(f"{p}: {describe_validation_error(e)}") from None
