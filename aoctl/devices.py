"""Opening the configured devices: the mirror behind its safety layer and channels, the two cameras.

One code path for the simulated bench and the lab: "sim" devices share one
SimulatedBench (whose truth tests and benchmarks may read), everything else comes from
the driver registry.  Closing ramps the mirror to its safe state first.
"""

from __future__ import annotations

from contextlib import ExitStack
from dataclasses import dataclass, field

from drivers.camera import Camera
from drivers.channels import MirrorChannels
from drivers.registry import make_camera, make_mirror
from drivers.safety import SafeMirror

from .config import CameraConfig, Config


@dataclass
class Devices:
    mirror: SafeMirror
    channels: MirrorChannels
    wfs_camera: Camera
    focal_camera: Camera
    bench: object | None = None  # the SimulatedBench when any device is simulated
    _stack: ExitStack = field(default_factory=ExitStack, repr=False)

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> Devices:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_devices(config: Config) -> Devices:
    """Open every device of `config`; on any failure, whatever was opened is closed again."""
    uses_sim = "sim" in (config.mirror.driver, config.wfs_camera.driver, config.focal_camera.driver)
    bench = None
    if uses_sim:
        from sim.bench import SimulatedBench

        bench = SimulatedBench(config.sim, config.mirror.layout)
    stack = ExitStack()
    try:
        if config.mirror.driver == "sim":
            from sim.devices import SimMirror

            driver = SimMirror(bench)
        else:
            driver = make_mirror(config.mirror.driver, config.mirror.options, config.mirror.layout)
        mirror = SafeMirror(driver, config.mirror.safety, command_log=config.mirror.command_log)
        stack.enter_context(mirror)

        def camera(c: CameraConfig, role: str) -> Camera:
            if c.driver == "sim":
                from sim.devices import SimFocalCamera, SimShackHartmannCamera

                cls = SimShackHartmannCamera if role == "wfs" else SimFocalCamera
                cam = cls(bench, c.settings)
            else:
                cam = make_camera(c.driver, c.options)
                cam.configure(**c.settings.model_dump())
            return stack.enter_context(cam)

        wfs = camera(config.wfs_camera, "wfs")
        focal = camera(config.focal_camera, "focal")
        return Devices(mirror, MirrorChannels(mirror), wfs, focal, bench, stack)
    except BaseException:
        stack.close()
        raise
