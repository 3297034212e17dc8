"""The configuration file (config.toml): pydantic models, loading and defaults.

Unknown keys are refused so a typo never silently falls back to a default.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from calibration.settings import ReconstructionSettings
from drivers.camera import CameraSettings
from drivers.mirror import ElectrodeLayout
from drivers.safety_limits import SafetyLimits
from drivers.wfs_geometry import WfsGeometry
from sim.settings import BenchSettings

from .control.calibration_settings import CalibrationConfig
from .control.loop_settings import LoopConfig
from .core.config_file import config_document
from .core.errors import InputError, describe_validation_error
from .daemon.settings import DaemonConfig
from .process import ProcessSettings

log = logging.getLogger("aoctl.config")


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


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
    options: dict = Field(default_factory=dict, description="driver options (drivers/cameras.py)")
    settings: CameraSettings = CameraSettings()


class Config(_Section):
    allow_simulated_with_real: bool = Field(
        False, description="open simulated devices beside real ones (status and telemetry say which)"
    )
    process: ProcessSettings = ProcessSettings()
    wfs: WfsGeometry = WfsGeometry()
    loop: LoopConfig = LoopConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    reconstruction: ReconstructionSettings = ReconstructionSettings()
    mirror: MirrorConfig = MirrorConfig()
    wfs_camera: CameraConfig = CameraConfig()
    focal_camera: CameraConfig = CameraConfig()
    sim: BenchSettings = BenchSettings()
    daemon: DaemonConfig = DaemonConfig()


# Keys that moved, so that an older config.toml gets the new place, not just "extra inputs".
MOVED = {
    ("calibration", "lock_file"): "nothing: each device is claimed by itself (docs/devices.md)",
    ("calibration", "torch_threads"): "[process] torch_threads",
    ("loop", "dm_fit_modes"): "nothing (a constant of aoctl/control/loop.py)",
    ("loop", "dropped_mode_weight"): "nothing (a constant of aoctl/control/loop.py)",
    ("loop", "realisable_fraction"): "nothing (a constant of aoctl/control/planning.py)",
    **{
        ("sim.wfs", key): "[wfs] (one geometry for the loop and the simulator)"
        for key in ("wavelength_um", "beam_mm", "pitch_um", "focal_mm", "pixel_um")
    },
    **{
        ("reconstruction", key): f"the flag {flag} of aoctl reconstruct"
        for key, flag in {
            "init": "--init",
            "starts": "--starts",
            "shared_shift": "--shared-shift",
            "pupil_pixels": "--pupil-pixels",
            "method_fourier": "--fourier",
            "dtype": "--dtype",
            "max_iter": "--max-iter",
            "seed": "--seed",
        }.items()
    },
    ("", "dataset"): "the flags of aoctl dataset generate",
    ("loop", "reference_modes"): "nothing (a constant of aoctl/control/loop.py)",
    **{
        ("calibration", key): "nothing (a constant of aoctl/control/calibration_policy.py)"
        for key in ("target_peak", "strehl_exposure_factor", "converged_strehl_change")
    },
    ("loop", "settle_fraction"): "nothing (a constant of aoctl/control/loop_policy.py)",
    ("loop", "settle_steps"): "nothing (a constant of aoctl/control/loop_policy.py)",
    ("sim.wfs", "adu_per_e"): "[sim.wfs] e_per_adu (electrons per ADU, 1 / the old value)",
    ("sim.focal", "adu_per_e"): "[sim.focal] e_per_adu (electrons per ADU, 1 / the old value)",
}


# Keys that no longer mean anything: an older config.toml still loads, with a warning that says why.
RETIRED = {
    ("process", "device_lock_file"): "each device is now claimed by itself, on its device node "
    "(docs/devices.md, 'One host per device'): remove it",
}


def _retire(raw: dict, where: Path) -> None:
    """Drop the retired keys from `raw`, with a warning each."""
    for (section, key), why in RETIRED.items():
        table = _section(raw, section)
        if key in table:
            del table[key]
            log.warning("%s: [%s] %s is no longer used: %s", where, section, key, why)


def _section(raw: dict, dotted: str) -> dict:
    for part in filter(None, dotted.split(".")):
        raw = raw.get(part) if isinstance(raw, dict) else None
    return raw if isinstance(raw, dict) else {}


def _moved_keys(raw: dict) -> list[str]:
    """One phrase per key of an older config.toml that now lives elsewhere."""
    out = []
    for (section, key), where in MOVED.items():
        if key in _section(raw, section):
            out.append(f"[{section}] {key} is now {where}" if section else f"[{key}] is now {where}")
    return out


def load_config(path: str | os.PathLike | None = None) -> Config:
    """`path`, else $AOCTL_CONFIG, else the built-in defaults (which the shipped config.toml repeats)."""
    p, raw = config_document(path)
    if p is None:
        return Config()
    moved = _moved_keys(raw)
    if moved:
        raise InputError(f"{p}: {'; '.join(moved)}")
    _retire(raw, p)
    try:
        return Config.model_validate(raw)
    except ValidationError as e:
        raise InputError(f"{p}: {describe_validation_error(e)}") from None
