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

from drivers import testkit
from drivers.camera import Camera
from drivers.cameras import OpenCVCamera, OpenCVCameraOptions, ReplayCamera, ReplayCameraOptions
from drivers.hv_controller import HVController, HVControllerOptions
from drivers.mirror import ElectrodeLayout, MirrorDriver
from drivers.transports import UsbTransport
from sim.bench import SimulatedBench
from sim.devices import SimFocalCamera, SimMirror, SimShackHartmannCamera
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


def test_the_kit_closes_what_a_failing_check_opened():
    made = []

    def failing(make) -> None:
        made.append(make())
        made[-1].open()
        raise AssertionError("the driver did something wrong")

    with pytest.raises(AssertionError, match="wrong"):
        testkit.run(failing, lambda: SimMirror(SimulatedBench(layout=LAYOUT)))
    assert len(made) == 1 and not made[0].is_open
