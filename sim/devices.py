"""The simulated bench's devices: the same interfaces as the lab hardware (drivers/)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from drivers.camera import Camera, CameraSettings, RawFrame
from drivers.errors import DeviceDisconnected, DeviceFault, DeviceTimeout
from drivers.mirror import MirrorDriver
from drivers.tiptilt import TipTiltLimits, TipTiltMount

from .bench import SimulatedBench


class SimMirror(MirrorDriver):
    """The bimorph's HV controller on the simulated bench."""

    simulated = True

    def __init__(self, bench: SimulatedBench, voltage_range: tuple[float, float] = (-300.0, 300.0)) -> None:
        super().__init__()
        self.bench = bench
        self.layout = bench.layout
        self.voltage_range = voltage_range
        self.commands = 0
        self._disconnected = False

    def _do_open(self) -> None:
        if self._disconnected and self.bench.faults.mirror_disconnect_after is not None:
            raise DeviceDisconnected("simulated HV controller: disconnected")
        self._disconnected = False  # the fault disarmed: plugged back

    def _do_close(self) -> None:
        pass

    def write(self, volts: np.ndarray) -> None:
        self._check_open()
        f = self.bench.faults
        if self._disconnected:
            raise DeviceDisconnected("simulated HV controller: link lost")
        self.commands += 1
        if f.mirror_disconnect_after is not None and self.commands > f.mirror_disconnect_after:
            self._disconnected = True
            raise DeviceDisconnected(f"simulated HV controller: link lost after {f.mirror_disconnect_after} commands")
        if f.mirror_naks_after is not None and self.commands > f.mirror_naks_after:
            raise DeviceFault("simulated HV controller refused the frame: controller fault (injected)")
        lo, hi = self.voltage_range
        v = np.asarray(volts, float)
        if v.shape != (self.n_electrodes,) or not np.all(np.isfinite(v)) or v.min() < lo or v.max() > hi:
            raise DeviceFault("simulated HV controller refused the frame: code out of range")
        self.bench.set_volts(v)

    def read_back(self) -> np.ndarray:
        self._check_open()
        if self._disconnected:
            raise DeviceDisconnected("simulated HV controller: link lost")
        return self.bench.volts.copy()


class SimTipTiltMount(TipTiltMount):
    """The tip/tilt mount on the simulated bench (its optics: [sim.mount])."""

    simulated = True
    role = "tiptilt"

    def __init__(self, bench: SimulatedBench, limits: TipTiltLimits | None = None) -> None:
        super().__init__(limits)
        self.bench = bench

    def _do_open(self) -> None:
        self._check_plugged()

    def _do_close(self) -> None:
        pass

    def _check_plugged(self) -> None:
        if self.role in self.bench.faults.unplugged:
            raise DeviceDisconnected("simulated tip/tilt mount: link lost (unplugged)")

    def _move(self, position: np.ndarray) -> None:
        self._check_plugged()
        self.bench.set_mount(position)

    def position(self) -> np.ndarray:
        self._check_open()
        self._check_plugged()
        return self.bench.mount_urad.copy()


class _SimCamera(Camera):
    role = ""

    def __init__(self, bench: SimulatedBench, settings: CameraSettings | None = None) -> None:
        super().__init__(settings)
        self.bench = bench

    def _open_device(self) -> None:
        pass

    def _do_close(self) -> None:
        pass

    def _configure(self, settings: CameraSettings) -> None:
        pass

    def _frame_period(self) -> float:
        raise NotImplementedError

    def _wait_for_frame(self, period: float) -> None:
        """Real time: sleep to the next frame slot (frames at most 1/fps apart); simulated: advance."""
        b = self.bench
        if not b.settings.timing.realtime:
            b.advance(period)
            return
        now = time.monotonic()
        due = getattr(self, "_next_frame", now)
        if due > now:
            time.sleep(due - now)
        self._next_frame = max(due, now) + period

    def _acquire(self, timeout_s: float) -> np.ndarray:
        b = self.bench
        if self.role in b.faults.unplugged:  # as a GigE Vision driver says it once the camera stops answering
            raise DeviceDisconnected(f"simulated {self.role} camera is gone (unplugged)")
        if b.faults.take_camera_timeout(self.role):
            b.advance(min(timeout_s, 0.05))
            raise DeviceTimeout(f"simulated {self.role} camera: no frame within {timeout_s} s (injected)")
        started = time.monotonic()  # on the simulated clock no wall time passes before the exposure
        self._wait_for_frame(max(self._frame_period(), self._settings.exposure_s))
        electrons = self._electrons() * b.faults.saturate.get(self.role, 1.0)
        pixels = self._expose(electrons)
        if b.settings.timing.realtime:
            return pixels  # it slept its exposure: delivery less the exposure is right
        return RawFrame(pixels, exposure_started=started)

    def status(self) -> dict[str, Any]:
        return {**super().status(), "simulated": True, "role": self.role}


class SimShackHartmannCamera(_SimCamera):
    """The WFS camera: spots from propagation through each lenslet."""

    role = "wfs"

    def __init__(self, bench: SimulatedBench, settings: CameraSettings | None = None) -> None:
        super().__init__(bench, settings)
        w = bench.settings.wfs
        self.sensor_shape = (w.sensor_px, w.sensor_px)
        self.bit_depth = w.bit_depth

    def _frame_period(self) -> float:
        return 1.0 / self.bench.settings.timing.wfs_fps

    def _electrons(self):
        return self.bench.wfs_electrons(self._settings.exposure_s)

    def _expose(self, electrons) -> np.ndarray:
        w = self.bench.settings.wfs
        e_per_adu = w.e_per_adu / self._settings.gain
        return self.bench.expose(electrons, w.read_noise_e, 0.0, e_per_adu, w.bit_depth, False, w.bias_adu)


class SimFocalCamera(_SimCamera):
    """The focal-spot CCD."""

    role = "focal"

    def __init__(self, bench: SimulatedBench, settings: CameraSettings | None = None) -> None:
        super().__init__(bench, settings)
        f = bench.settings.focal
        self.sensor_shape = (f.size, f.size)
        self.bit_depth = f.bit_depth

    def _frame_period(self) -> float:
        return 1.0 / self.bench.settings.timing.focal_fps

    def _electrons(self):
        return self.bench.focal_electrons(self._settings.exposure_s)

    def _expose(self, electrons) -> np.ndarray:
        f = self.bench.settings.focal
        e_per_adu = f.e_per_adu / self._settings.gain  # the camera's gain setting multiplies the ADU
        return self.bench.expose(electrons, f.read_noise_e, f.background_e, e_per_adu, f.bit_depth, True, f.bias_adu)
