"""Drivers chosen by name in config.toml; third-party drivers plug in through entry points.

A driver package declares, in its pyproject.toml,

    [project.entry-points."aoctl.mirrors"]
    acme-hv = "acme_aoctl:make_mirror"        # (options: dict, layout) -> MirrorDriver
    [project.entry-points."aoctl.cameras"]
    acme-cam = "acme_aoctl:make_camera"       # (options: dict) -> Camera

and `driver = "acme-hv"` in config.toml selects it.  The simulated bench ("sim") is not
here: drivers never import the simulator; the device assembly above handles it.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import entry_points

from pydantic import BaseModel, ValidationError

from aoctl.errors import InputError, describe_validation_error

from .camera import Camera
from .mirror import ElectrodeLayout, MirrorDriver

MIRROR_GROUP, CAMERA_GROUP = "aoctl.mirrors", "aoctl.cameras"


def _options(model: type[BaseModel], options: dict, where: str) -> BaseModel:
    try:
        return model.model_validate(options)
    except ValidationError as e:
        raise InputError(f"{where}: {describe_validation_error(e)}") from None


def _hv(transport: str) -> Callable[[dict, ElectrodeLayout], MirrorDriver]:
    def make(options: dict, layout: ElectrodeLayout) -> MirrorDriver:
        from .hv_controller import HVController, HVControllerConfig

        cfg = _options(HVControllerConfig, {**options, "transport": transport}, f"mirror hv-{transport}")
        return HVController(cfg, layout)

    return make


def _camera(kind: str) -> Callable[[dict], Camera]:
    def make(options: dict) -> Camera:
        from . import cameras

        model, cls = {
            "opencv": (cameras.OpenCVCameraConfig, cameras.OpenCVCamera),
            "replay": (cameras.ReplayCameraConfig, cameras.ReplayCamera),
            "genicam": (cameras.GenICamCameraConfig, cameras.GenICamCamera),
        }[kind]
        return cls(_options(model, options, f"camera {kind}"))

    return make


BUILTIN_MIRRORS = {"hv-serial": _hv("serial"), "hv-usb": _hv("usb")}
BUILTIN_CAMERAS = {name: _camera(name) for name in ("opencv", "replay", "genicam")}


def _lookup(name: str, builtin: dict, group: str):
    if name in builtin:
        return builtin[name]
    found = [ep for ep in entry_points(group=group) if ep.name == name]
    if not found:
        known = sorted(builtin) + sorted(ep.name for ep in entry_points(group=group))
        raise InputError(f"no driver {name!r} (known: {', '.join(known)}, or 'sim')")
    try:
        return found[0].load()
    except Exception as e:  # noqa: BLE001 - a broken plug-in is reported, not raised through
        raise InputError(f"driver {name!r} ({found[0].value}) failed to load: {e}") from None


def make_mirror(name: str, options: dict, layout: ElectrodeLayout) -> MirrorDriver:
    driver = _lookup(name, BUILTIN_MIRRORS, MIRROR_GROUP)(options, layout)
    if not isinstance(driver, MirrorDriver):
        raise InputError(f"driver {name!r} did not return a MirrorDriver")
    return driver


def make_camera(name: str, options: dict) -> Camera:
    camera = _lookup(name, BUILTIN_CAMERAS, CAMERA_GROUP)(options)
    if not isinstance(camera, Camera):
        raise InputError(f"driver {name!r} did not return a Camera")
    return camera
