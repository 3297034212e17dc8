"""Opening the configured devices: the mirror behind its safety layer and channels, the two cameras.

One code path for the simulated bench and the lab: "sim" devices share one
SimulatedBench (whose truth tests and benchmarks may read), everything else comes from
the driver registry.  Closing ramps the mirror to its safe state first.

Simulated and real devices are not mixed unless the config says so
(`allow_simulated_with_real`): a simulated camera beside a real mirror closes the loop on
noise and drives the mirror to its limits.  A real mirror needs its own [mirror.layout],
or the neighbour limit would protect the simulator's electrodes instead of the lab's.
"""

from __future__ import annotations

import logging
from contextlib import ExitStack
from dataclasses import dataclass, field

from drivers.camera import Camera
from drivers.channels import MirrorChannels
from drivers.registry import DriverContext, make_camera, make_mirror, make_tiptilt, opened
from drivers.safety import SafeMirror
from drivers.tiptilt import TipTiltMount
from drivers.truth import BenchTruth

from .config import CameraDeviceSettings, Config
from .core.errors import InputError

ROLES = ("mirror", "wfs_camera", "focal_camera")  # and "tiptilt" where a mount is configured
log = logging.getLogger("aoctl.devices")


@dataclass
class Devices:
    mirror: SafeMirror
    channels: MirrorChannels
    wfs_camera: Camera
    focal_camera: Camera
    truth: BenchTruth | None = None  # what the simulator knows (None on hardware): for results
    bench: object | None = None  # the SimulatedBench itself, for tests and benchmarks (faults, drift)
    simulated: tuple[str, ...] = ()  # the roles of ROLES that are simulated
    _stack: ExitStack = field(default_factory=ExitStack, repr=False)
    tiptilt: TipTiltMount | None = None  # the tip/tilt mount, where [tiptilt] names one

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> Devices:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def simulated_roles(config: Config) -> tuple[str, ...]:
    """The device roles `config` simulates; InputError if it mixes them with real ones unasked, or
    names a real mirror without its electrode layout."""
    drivers = {role: getattr(config, role).driver for role in ROLES}
    if config.tiptilt.driver:
        drivers["tiptilt"] = config.tiptilt.driver
    sims = tuple(role for role, name in drivers.items() if name == "sim")
    reals = [f"{role} ({name})" for role, name in drivers.items() if name != "sim"]
    if sims and reals and not config.allow_simulated_with_real:
        raise InputError(
            f"config mixes real devices ({', '.join(reals)}) with simulated ones ({', '.join(sims)}): "
            "name real drivers for all three, or set allow_simulated_with_real = true"
        )
    if drivers["mirror"] != "sim" and "layout" not in config.mirror.model_fields_set:
        raise InputError(
            f"[mirror] driver {drivers['mirror']!r} needs an explicit [mirror.layout]: the neighbour limit "
            "must protect this mirror's electrodes, not the default layout's"
        )
    return sims


def open_devices(config: Config) -> Devices:
    """Open every device of `config`; on any failure, whatever was opened is closed again.

    The simulator's truth, or one a driver package offers through its DriverContext, goes to
    Devices.truth (drivers.truth: None on hardware)."""
    sims = simulated_roles(config)
    if sims and len(sims) < len(ROLES) + bool(config.tiptilt.driver):
        log.warning("simulated devices beside real ones (allow_simulated_with_real): %s", ", ".join(sims))
    bench = None
    if sims:
        from sim.bench import SimulatedBench

        bench = SimulatedBench(config.sim, config.mirror.layout, config.wfs)
    context = DriverContext("mirror", config.mirror.layout)
    stack = ExitStack()

    def enter(device, name: str):
        opened(device, name)
        stack.push(device)
        return device

    try:
        if config.mirror.driver == "sim":
            from sim.devices import SimMirror

            driver = SimMirror(bench)
        else:
            driver = make_mirror(config.mirror.driver, config.mirror.options, config.mirror.layout, context)
        mirror = enter(SafeMirror(driver, config.mirror.safety, command_log=config.mirror.command_log),
                       config.mirror.driver)  # fmt: skip

        def camera(c: CameraDeviceSettings, role: str) -> Camera:
            if c.driver == "sim":
                from sim.devices import SimFocalCamera, SimShackHartmannCamera

                cls = SimShackHartmannCamera if role == "wfs" else SimFocalCamera
                cam = cls(bench, c.settings)
            else:
                cam = make_camera(c.driver, c.options, context.for_role(role))
                cam.configure(**c.settings.model_dump())
            return enter(cam, c.driver)

        wfs = camera(config.wfs_camera, "wfs")
        focal = camera(config.focal_camera, "focal")
        mount = None
        t = config.tiptilt
        if t.driver == "sim":
            from sim.devices import SimTipTiltMount

            mount = enter(SimTipTiltMount(bench, t.limits), t.driver)
        elif t.driver:
            mount = enter(make_tiptilt(t.driver, t.options, t.limits, context.for_role("tiptilt")), t.driver)
        truth = bench if bench is not None else context.truth
        return Devices(mirror, MirrorChannels(mirror), wfs, focal, truth, bench, sims, stack, tiptilt=mount)
    except BaseException:
        stack.close()
        raise
