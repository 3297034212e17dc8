"""The device interfaces' contracts (drivers/testkit.py), run against every implementation we ship.

One mirror contract: the simulated bench's mirror, the HV controller on an emulated controller
behind a pseudo-terminal, and the same driver over USB with a fake pyusb backend.  One camera
contract: both simulated cameras, the replay camera and the OpenCV camera on real files.  A new
driver joins by adding a factory to MIRRORS or CAMERAS; a lab's own package runs the same kit.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

import cv2
import numpy as np
import pytest

from drivers import testkit, tiptilt_testkit
from drivers.camera import Camera
from drivers.cameras import OpenCVCamera, OpenCVCameraOptions, ReplayCamera, ReplayCameraOptions
from drivers.hv_controller import HVController, HVControllerOptions
from drivers.mirror import ElectrodeLayout, MirrorDriver
from drivers.tiptilt import TipTiltLimits
from drivers.transports import UsbTransport
from sim.bench import SimulatedBench
from sim.devices import SimFocalCamera, SimMirror, SimShackHartmannCamera, SimTipTiltMount
from sim.hv_emulator import EmulatedHVController, HVControllerEngine
from sim.usb_backend import PID, VID, EngineBackend

LAYOUT = ElectrodeLayout()
N = LAYOUT.n_electrodes


# --- the mirrors: each a context giving a factory of fresh, unopened drivers ----------------
@contextlib.contextmanager
def sim_mirror() -> Iterator[Callable[[], MirrorDriver]]:
    bench = SimulatedBench(layout=LAYOUT)
    yield lambda: SimMirror(bench)


@contextlib.contextmanager
def hv_serial() -> Iterator[Callable[[], MirrorDriver]]:
    with EmulatedHVController(N, latency_s=0.002) as emu:
        yield lambda: HVController(HVControllerOptions(port=emu.port, timeout_s=0.2), LAYOUT)


@contextlib.contextmanager
def hv_usb() -> Iterator[Callable[[], MirrorDriver]]:
    backend = EngineBackend(HVControllerEngine(N))

    def make() -> MirrorDriver:
        transport = UsbTransport(VID, PID, backend=backend)
        return HVController(HVControllerOptions(transport="usb", timeout_s=0.05), LAYOUT, transport=transport)

    yield make


MIRRORS: dict[str, Callable[[], contextlib.AbstractContextManager]] = {
    "sim": sim_mirror,
    "hv-serial-pty": hv_serial,
    "hv-usb-fake": hv_usb,
}


@pytest.mark.parametrize("check", testkit.MIRROR_CHECKS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("name", sorted(MIRRORS))
def test_every_mirror_keeps_the_contract(name, check):
    with MIRRORS[name]() as factory:
        testkit.run(check, factory)


# --- the mirrors' faults: each a context giving a factory and the fault to inject ------------
@contextlib.contextmanager
def sim_mirror_unplugged() -> Iterator[tuple[Callable[[], MirrorDriver], testkit.Fault]]:
    bench = SimulatedBench(layout=LAYOUT)

    @contextlib.contextmanager
    def unplugged(mirror):
        bench.faults.mirror_disconnect_after = mirror.commands
        try:
            yield
        finally:
            bench.faults.mirror_disconnect_after = None

    yield (lambda: SimMirror(bench)), unplugged


@contextlib.contextmanager
def hv_serial_silent() -> Iterator[tuple[Callable[[], MirrorDriver], testkit.Fault]]:
    with EmulatedHVController(N, latency_s=0.002) as emu:

        @contextlib.contextmanager
        def silent(mirror):
            emu.misbehave("no_reply", 10_000)  # every request lost on the line
            try:
                yield
            finally:
                emu.behave()

        yield (lambda: HVController(HVControllerOptions(port=emu.port, timeout_s=0.2), LAYOUT)), silent


@contextlib.contextmanager
def hv_usb_unplugged() -> Iterator[tuple[Callable[[], MirrorDriver], testkit.Fault]]:
    backend = EngineBackend(HVControllerEngine(N))

    def make() -> MirrorDriver:
        transport = UsbTransport(VID, PID, backend=backend)
        return HVController(HVControllerOptions(transport="usb", timeout_s=0.05), LAYOUT, transport=transport)

    @contextlib.contextmanager
    def unplugged(mirror):
        backend.unplugged = True
        try:
            yield
        finally:
            backend.unplugged = False

    yield make, unplugged


MIRROR_FAULTS: dict[str, Callable[[], contextlib.AbstractContextManager]] = {
    "sim-unplugged": sim_mirror_unplugged,
    "hv-serial-pty-silent": hv_serial_silent,
    "hv-usb-fake-unplugged": hv_usb_unplugged,
}
SLOW_FAULTS = {"hv-serial-pty-silent"}  # seconds of the driver's timeouts and retries


@pytest.mark.parametrize("check", testkit.MIRROR_FAULT_CHECKS, ids=lambda c: c.__name__)
@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW_FAULTS else n for n in sorted(MIRROR_FAULTS)]
)
def test_every_mirror_survives_its_faults(name, check):
    with MIRROR_FAULTS[name]() as (factory, fault):
        testkit.run_fault(check, factory, fault)


# --- the cameras --------------------------------------------------------------------------
def _grey_frames(n: int, shape: tuple[int, int], top: int, dtype) -> list[np.ndarray]:
    return [np.full(shape, (i + 1) * top // (n + 1), dtype) for i in range(n)]


def replay_camera(tmp_path) -> Camera:
    np.savez(tmp_path / "rec.npz", frames=np.stack(_grey_frames(4, (40, 56), 4095, np.uint16)))
    return ReplayCamera(ReplayCameraOptions(path=str(tmp_path / "rec.npz")))


def opencv_camera(tmp_path) -> Camera:
    for i, f in enumerate(_grey_frames(6, (40, 56), 4095, np.uint16)):
        cv2.imwrite(str(tmp_path / f"img_{i:04d}.png"), f)
    return OpenCVCamera(OpenCVCameraOptions(source=str(tmp_path / "img_%04d.png"), bit_depth=16))


CAMERAS: dict[str, Callable] = {
    "sim-wfs": lambda tmp_path: SimShackHartmannCamera(SimulatedBench()),
    "sim-focal": lambda tmp_path: SimFocalCamera(SimulatedBench()),
    "replay": replay_camera,
    "opencv": opencv_camera,
}


@pytest.mark.parametrize("check", testkit.CAMERA_CHECKS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_every_camera_keeps_the_contract(name, check, tmp_path):
    testkit.run(check, lambda: CAMERAS[name](tmp_path))


@pytest.mark.parametrize("role", ["wfs", "focal"])
def test_a_simulated_camera_unplugged_is_said_and_delivers_again(role):
    bench = SimulatedBench()
    make = (lambda: SimShackHartmannCamera(bench)) if role == "wfs" else (lambda: SimFocalCamera(bench))

    @contextlib.contextmanager
    def unplugged(camera):
        bench.faults.unplugged.add(role)
        try:
            yield
        finally:
            bench.faults.unplugged.discard(role)

    for check in testkit.CAMERA_FAULT_CHECKS:
        testkit.run_fault(check, make, unplugged)


def test_the_kit_closes_what_a_failing_check_opened():
    made = []

    def failing(make) -> None:
        made.append(make())
        made[-1].open()
        raise AssertionError("the driver did something wrong")

    with pytest.raises(AssertionError, match="wrong"):
        testkit.run(failing, lambda: SimMirror(SimulatedBench(layout=LAYOUT)))
    assert len(made) == 1 and not made[0].is_open


@pytest.mark.parametrize("check", tiptilt_testkit.MOUNT_CHECKS, ids=lambda c: c.__name__)
def test_the_simulated_tip_tilt_mount_keeps_the_contract(check):
    bench = SimulatedBench()
    testkit.run(check, lambda: SimTipTiltMount(bench, TipTiltLimits(x_urad=(-300.0, 500.0), y_urad=(-100.0, 100.0))))


def test_the_simulated_tip_tilt_mount_unplugged_is_said_and_works_again():
    bench = SimulatedBench()

    @contextlib.contextmanager
    def unplugged(mount):
        bench.faults.unplugged.add("tiptilt")
        try:
            yield
        finally:
            bench.faults.unplugged.discard("tiptilt")

    for check in tiptilt_testkit.MOUNT_FAULT_CHECKS:
        testkit.run_fault(check, lambda: SimTipTiltMount(bench), unplugged)


def test_the_mount_kit_finds_a_mount_that_moves_beyond_its_limits():
    """A driver that clips a refused position instead of refusing it (the base class bypassed) fails the kit."""

    class Clipping(SimTipTiltMount):
        def move_to(self, position):
            self._move(self.limits.clip(np.nan_to_num(np.asarray(position, float))))
            self.moves += 1

    with pytest.raises(AssertionError, match="1.01"):
        testkit.run(tiptilt_testkit.mount_refuses_beyond_its_limits_and_stays, lambda: Clipping(SimulatedBench()))
