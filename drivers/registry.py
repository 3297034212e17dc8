"""Drivers chosen by name in config.toml; third-party drivers plug in through entry points.

A driver package declares, in its pyproject.toml,

    [project.entry-points."aoctl.mirrors"]
    acme-hv = "acme_aoctl:make_mirror"        # (options: dict, layout[, context=]) -> MirrorDriver
    [project.entry-points."aoctl.cameras"]
    acme-cam = "acme_aoctl:make_camera"       # (options: dict[, context=]) -> Camera
    [project.entry-points."aoctl.tiptilt"]
    acme-tt = "acme_aoctl:make_tiptilt"       # (options: dict, limits[, context=]) -> TipTiltMount

and `driver = "acme-hv"` in config.toml selects it.  A factory that takes a `context` keyword gets a
DriverContext: the device's role, the mirror's layout, a dict shared by every factory of one opening
(drivers of one package can share a bench through it) and `offer_truth` for a simulator's truth
(drivers.truth).  The simulated bench ("sim") is not here: drivers never import the simulator; the
device assembly above handles it.  docs/drivers.md is the guide.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib.metadata import entry_points

from pydantic import BaseModel, ValidationError

from aoctl.core.errors import AoctlError, InputError, describe_validation_error

from .camera import Camera
from .errors import DeviceError
from .mirror import ElectrodeLayout, MirrorDriver
from .tiptilt import TipTiltLimits, TipTiltMount
from .truth import BenchTruth

MIRROR_GROUP, CAMERA_GROUP, TIPTILT_GROUP = "aoctl.mirrors", "aoctl.cameras", "aoctl.tiptilt"


class DriverFailed(DeviceError):
    """A driver's factory or open() raised something other than aoctl's own errors."""


@dataclass
class DriverContext:
    """What a factory may know beyond its options: one per device, `shared` and the truth per opening."""

    role: str  # "mirror", "wfs", "focal" or "tiptilt"
    layout: ElectrodeLayout
    shared: dict = field(default_factory=dict)
    _truth: list = field(default_factory=list)  # shared by the contexts of one opening

    def offer_truth(self, truth: BenchTruth) -> None:
        """A simulator's truth (true Strehl, fitting limit): calibration results report it."""
        if not isinstance(truth, BenchTruth):
            raise InputError(f"{self.role} driver offered a truth without true_strehl and fitting_limit_strehl")
        self._truth[:] = [truth]

    @property
    def truth(self) -> BenchTruth | None:
        return self._truth[0] if self._truth else None

    def for_role(self, role: str) -> DriverContext:
        return DriverContext(role, self.layout, self.shared, self._truth)


@contextmanager
def _one_line(name: str, what: str):
    """Inside, anything a driver raises but aoctl's own errors becomes one DriverFailed line."""
    try:
        yield
    except AoctlError:
        raise
    except Exception as e:  # noqa: BLE001 - a lab's driver: one clear line, not an internal error
        raise DriverFailed(f"driver {name!r} failed to {what}: {type(e).__name__}: {e}") from e


def _call(factory: Callable, name: str, context: DriverContext | None, *args):
    """factory(*args[, context=]), failures as one DriverFailed line."""
    try:
        takes_context = "context" in inspect.signature(factory).parameters
    except (TypeError, ValueError):
        takes_context = False
    with _one_line(name, "start"):
        if takes_context and context is not None:
            return factory(*args, context=context)
        return factory(*args)


def _options(model: type[BaseModel], options: dict, where: str) -> BaseModel:
    try:
        return model.model_validate(options)
    except ValidationError as e:
        raise InputError(f"{where}: {describe_validation_error(e)}") from None


def _hv(transport: str) -> Callable[[dict, ElectrodeLayout], MirrorDriver]:
    def make(options: dict, layout: ElectrodeLayout) -> MirrorDriver:
        from .hv_controller import HVController, HVControllerOptions

        cfg = _options(HVControllerOptions, {**options, "transport": transport}, f"mirror hv-{transport}")
        return HVController(cfg, layout)

    return make


def _camera(kind: str) -> Callable[[dict], Camera]:
    def make(options: dict) -> Camera:
        from . import aravis_camera, cameras, genicam_camera, pylon_camera

        model, cls = {
            "opencv": (cameras.OpenCVCameraOptions, cameras.OpenCVCamera),
            "replay": (cameras.ReplayCameraOptions, cameras.ReplayCamera),
            "genicam": (genicam_camera.GenICamCameraOptions, genicam_camera.GenICamCamera),
            "pylon": (pylon_camera.PylonCameraOptions, pylon_camera.PylonCamera),
            "aravis": (aravis_camera.AravisCameraOptions, aravis_camera.AravisCamera),
        }[kind]
        return cls(_options(model, options, f"camera {kind}"))

    return make


BUILTIN_MIRRORS = {"hv-serial": _hv("serial"), "hv-usb": _hv("usb")}
BUILTIN_CAMERAS = {name: _camera(name) for name in ("opencv", "replay", "genicam", "pylon", "aravis")}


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


def make_mirror(
    name: str, options: dict, layout: ElectrodeLayout, context: DriverContext | None = None
) -> MirrorDriver:
    driver = _call(_lookup(name, BUILTIN_MIRRORS, MIRROR_GROUP), name, context, options, layout)
    if not isinstance(driver, MirrorDriver):
        raise InputError(f"driver {name!r} did not return a MirrorDriver")
    return driver


def make_camera(name: str, options: dict, context: DriverContext | None = None) -> Camera:
    camera = _call(_lookup(name, BUILTIN_CAMERAS, CAMERA_GROUP), name, context, options)
    if not isinstance(camera, Camera):
        raise InputError(f"driver {name!r} did not return a Camera")
    return camera


def make_tiptilt(name: str, options: dict, limits: TipTiltLimits, context: DriverContext | None = None) -> TipTiltMount:
    """A lab's tip/tilt mount from its entry point (no mount driver ships built in: their protocols vary
    by maker); the factory gets the configured limits, which the mount then enforces."""
    mount = _call(_lookup(name, {}, TIPTILT_GROUP), name, context, options, limits)
    if not isinstance(mount, TipTiltMount):
        raise InputError(f"driver {name!r} did not return a TipTiltMount")
    return mount


def opened(device, name: str):
    """`device` opened (its __enter__), a failure other than aoctl's own errors as one DriverFailed line."""
    with _one_line(name, "open"):
        return device.__enter__()
