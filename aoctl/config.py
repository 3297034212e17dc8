"""The configuration file (config.toml): pydantic models, loading and defaults.

Unknown keys are refused so a typo never silently falls back to a default.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from calibration.settings import ReconstructionSettings
from drivers.camera import CameraSettings
from drivers.mirror import ElectrodeLayout
from drivers.safety_limits import SafetyLimits
from drivers.tiptilt import TipTiltLimits
from drivers.wfs_geometry import WfsGeometry
from sim.settings import BenchSettings

from .control.calibration_settings import CalibrationSettings
from .control.loop_settings import LoopSettings
from .control.tiptilt import TipTiltServoSettings
from .core.config_file import config_document
from .core.errors import InputError, describe_validation_error
from .daemon.settings import DaemonSettings
from .process import ProcessSettings

log = logging.getLogger("aoctl.config")


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MirrorSettings(_Section):
    """[mirror]: which driver, its options, the electrode layout and the safety limits."""

    driver: str = Field("sim", description="sim | hv-serial | hv-usb | an 'aoctl.mirrors' entry point")
    options: dict = Field(default_factory=dict, description="driver options (drivers/hv_controller.py)")
    layout: ElectrodeLayout = ElectrodeLayout()
    safety: SafetyLimits = SafetyLimits()
    command_log: str | None = Field(None, description="JSON-lines file of every applied vector")


class CameraDeviceSettings(_Section):
    """[wfs_camera] / [focal_camera]: driver, its options, and the starting camera settings."""

    driver: str = Field(
        "sim", description="sim | opencv | replay | genicam | pylon | aravis | an 'aoctl.cameras' entry point"
    )
    options: dict = Field(default_factory=dict, description="driver options (drivers/cameras.py)")
    settings: CameraSettings = CameraSettings()


class TipTiltSettings(TipTiltServoSettings):
    """[tiptilt]: a tip/tilt mount in the common path, if the lab has one (docs/devices.md): the loop hands it
    the tilt, so the mirror spends no stroke on it and the focal spot is held at no cost to the mirror."""

    driver: str = Field("", description="'' (none) | sim | an 'aoctl.tiptilt' entry point")
    options: dict = Field(default_factory=dict, description="driver options")
    limits: TipTiltLimits = TipTiltLimits()


class Config(_Section):
    allow_simulated_with_real: bool = Field(
        False, description="open simulated devices beside real ones (status and telemetry say which)"
    )
    process: ProcessSettings = ProcessSettings()
    wfs: WfsGeometry = WfsGeometry()
    loop: LoopSettings = LoopSettings()
    calibration: CalibrationSettings = CalibrationSettings()
    reconstruction: ReconstructionSettings = ReconstructionSettings()
    mirror: MirrorSettings = MirrorSettings()
    wfs_camera: CameraDeviceSettings = CameraDeviceSettings()
    focal_camera: CameraDeviceSettings = CameraDeviceSettings()
    tiptilt: TipTiltSettings = TipTiltSettings()
    sim: BenchSettings = BenchSettings()
    daemon: DaemonSettings = DaemonSettings()


# An older config.toml keeps working: a key that moved is read from its old place (a warning says where
# it lives now), a key that no longer means anything is dropped (a warning says why).  The lab's file is
# never rewritten; the warnings say what to change in it.
RENAMED: dict[tuple[str, str], tuple[str, str, Callable[[Any], Any] | None, str]] = {
    ("calibration", "torch_threads"): ("process", "torch_threads", None, ""),
    **{
        ("sim.wfs", key): ("wfs", key, None, " (one geometry for the loop and the simulator)")
        for key in ("wavelength_um", "beam_mm", "pitch_um", "focal_mm", "pixel_um")
    },
    ("sim.wfs", "adu_per_e"): ("sim.wfs", "e_per_adu", lambda v: 1.0 / v, " (electrons per ADU, 1 / the old value)"),
    ("sim.focal", "adu_per_e"): (
        "sim.focal",
        "e_per_adu",
        lambda v: 1.0 / v,
        " (electrons per ADU, 1 / the old value)",
    ),
}
RETIRED = {
    ("calibration", "lock_file"): "each device is claimed by itself (docs/devices.md)",
    ("process", "device_lock_file"): "each device is now claimed by itself, on its device node "
    "(docs/devices.md, 'One host per device')",
    ("loop", "dm_fit_modes"): "a constant of aoctl/control/loop.py",
    ("loop", "dropped_mode_weight"): "a constant of aoctl/control/loop.py",
    ("loop", "realisable_fraction"): "a constant of aoctl/control/planning.py",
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
    **{
        ("calibration", key): "a constant of aoctl/control/calibration_policy.py"
        for key in ("target_peak", "strehl_exposure_factor", "converged_strehl_change")
    },
    ("loop", "settle_fraction"): "a constant of aoctl/control/loop_policy.py",
    ("loop", "settle_steps"): "a constant of aoctl/control/loop_policy.py",
}


def _section(raw: dict, dotted: str, make: bool = False) -> dict:
    for part in filter(None, dotted.split(".")):
        if make and not isinstance(raw.get(part), dict):
            raw[part] = {}
        raw = raw.get(part) if isinstance(raw, dict) else None
    return raw if isinstance(raw, dict) else {}


def _name(section: str, key: str) -> str:
    return f"[{section}] {key}" if section else f"[{key}]"


def _migrate(raw: dict, where: Path) -> None:
    """Older keys of `raw` moved to their new places, or dropped; a warning for each."""
    for (section, key), (new_section, new_key, convert, note) in RENAMED.items():
        old = _section(raw, section)
        if key not in old:
            continue
        value = old.pop(key)
        try:
            value = convert(value) if convert is not None else value
        except (TypeError, ValueError, ZeroDivisionError):
            raise InputError(f"{where}: {_name(section, key)} = {value!r} cannot be read as {new_key}") from None
        target = _section(raw, new_section, make=True)
        if new_key in target and target[new_key] != value:
            raise InputError(
                f"{where}: {_name(section, key)} and {_name(new_section, new_key)} are both set, to different "
                f"values: remove the old one"
            )
        target[new_key] = value
        log.warning("%s: %s is now %s%s: read from the old place this time; move it there",
                    where, _name(section, key), _name(new_section, new_key), note)  # fmt: skip
    for (section, key), why in RETIRED.items():
        table = raw if not section else _section(raw, section)
        if key in table:
            del table[key]
            log.warning("%s: %s is no longer used (now %s): remove it", where, _name(section, key), why)


def load_config(path: str | os.PathLike | None = None) -> Config:
    """`path`, else $AOCTL_CONFIG, else the built-in defaults (the shipped config.toml shows those a lab sets)."""
    p, raw = config_document(path)
    if p is None:
        return Config()
    _migrate(raw, p)
    try:
        return Config.model_validate(raw)
    except ValidationError as e:
        raise InputError(f"{p}: {describe_validation_error(e)}") from None
