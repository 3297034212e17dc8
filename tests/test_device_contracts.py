"""The device interfaces' contracts, run against every implementation we ship (python-microscope's style).

One mirror contract: the simulated bench's mirror, the HV controller on an emulated controller
behind a pseudo-terminal, and the same driver over USB with a fake pyusb backend.  One camera
contract: both simulated cameras, the replay camera and the OpenCV camera on real files.  A new
driver joins by adding a factory to MIRRORS or CAMERAS.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

import cv2
import numpy as np
import pytest

from drivers.camera import Camera
from drivers.cameras import OpenCVCamera, OpenCVCameraConfig, ReplayCamera, ReplayCameraConfig
from drivers.errors import DeviceError, NotOpen, OutOfRange
from drivers.hv_controller import HVController, HVControllerConfig
from drivers.mirror import ElectrodeLayout, MirrorDriver
from drivers.safety import SafeMirror, SafetyLimits
from drivers.transports import UsbTransport
from sim.bench import SimulatedBench
from sim.devices import SimFocalCamera, SimMirror, SimShackHartmannCamera
from sim.hv_emulator import EmulatedHVController, HVControllerEngine
from tests.test_hv_usb import PID, VID, FakeBackend

LAYOUT = ElectrodeLayout()
N = LAYOUT.n_electrodes
LIMITS = SafetyLimits(min_v=-200, max_v=200, max_neighbour_delta_v=150, max_step_v=40, step_interval_s=0)


# --- the mirrors --------------------------------------------------------------------------
@contextlib.contextmanager
def sim_mirror() -> Iterator[MirrorDriver]:
    yield SimMirror(SimulatedBench(layout=LAYOUT))


@contextlib.contextmanager
def hv_serial() -> Iterator[MirrorDriver]:
    with EmulatedHVController(N, latency_s=0.002) as emu:
        yield HVController(HVControllerConfig(port=emu.port, timeout_s=0.2), LAYOUT)


@contextlib.contextmanager
def hv_usb() -> Iterator[MirrorDriver]:
    transport = UsbTransport(VID, PID, backend=FakeBackend(HVControllerEngine(N)))
    yield HVController(HVControllerConfig(transport="usb", timeout_s=0.05), LAYOUT, transport=transport)


MIRRORS: dict[str, Callable[[], contextlib.AbstractContextManager[MirrorDriver]]] = {
    "sim": sim_mirror,
    "hv-serial-pty": hv_serial,
    "hv-usb-fake": hv_usb,
}


@pytest.fixture(params=sorted(MIRRORS))
def mirror(request) -> Iterator[MirrorDriver]:
    with MIRRORS[request.param]() as driver:
        try:
            yield driver
        finally:
            driver.close()


def allowed_vector(seed: int) -> np.ndarray:
    """A vector well within LIMITS (neighbours included)."""
    return np.random.default_rng(seed).uniform(-60, 60, N)


def test_a_mirror_describes_itself_before_it_is_opened(mirror):
    assert mirror.n_electrodes == LAYOUT.n_electrodes and not mirror.is_open
    lo, hi = mirror.voltage_range
    assert lo < 0 < hi
    assert set(mirror.safety_report()) >= {"watchdog_s", "firmware_limits", "armed"}
    with pytest.raises(NotOpen):
        mirror.write(np.zeros(N))


def test_a_mirror_holds_what_it_was_sent(mirror):
    with mirror:
        for seed in range(3):
            v = allowed_vector(seed)
            mirror.write(v)
            held = mirror.read_back()
            assert held.shape == (N,)
            assert np.abs(held - mirror.quantize(v)).max() <= 1e-9 + mirror.resolution_v
            assert np.abs(mirror.quantize(v) - v).max() <= mirror.resolution_v / 2 + 1e-9


@pytest.mark.parametrize("bad", ["short", "nan", "beyond_range"])
def test_a_mirror_refuses_a_bad_vector_and_keeps_what_it_held(mirror, bad):
    with mirror:
        v = allowed_vector(7)
        mirror.write(v)
        before = mirror.read_back()
        lo, hi = mirror.voltage_range
        wrong = {"short": np.zeros(N - 1), "nan": np.full(N, np.nan), "beyond_range": np.full(N, hi + 50.0)}[bad]
        with pytest.raises((DeviceError, ValueError)):
            mirror.write(wrong)
        assert np.allclose(mirror.read_back(), before)


def test_a_mirror_behind_the_safety_layer_ramps_and_ends_safe(mirror):
    safe = SafeMirror(mirror, LIMITS)
    with safe:
        target = np.full(N, 150.0)
        safe.apply(target)
        assert np.allclose(mirror.read_back(), target, atol=mirror.resolution_v + 1e-9)
        with pytest.raises(OutOfRange):
            safe.apply(np.full(N, 250.0))
        assert np.allclose(mirror.read_back(), target, atol=mirror.resolution_v + 1e-9)
    mirror.open()  # what the controller holds after the layer closed: the safe state
    assert np.allclose(mirror.read_back(), LIMITS.safe_v, atol=mirror.resolution_v + 1e-9)


# --- the cameras --------------------------------------------------------------------------
def _grey_frames(n: int, shape: tuple[int, int], top: int, dtype) -> list[np.ndarray]:
    return [np.full(shape, (i + 1) * top // (n + 1), dtype) for i in range(n)]


def replay_camera(tmp_path) -> Camera:
    np.savez(tmp_path / "rec.npz", frames=np.stack(_grey_frames(4, (40, 56), 4095, np.uint16)))
    return ReplayCamera(ReplayCameraConfig(path=str(tmp_path / "rec.npz")))


def opencv_camera(tmp_path) -> Camera:
    for i, f in enumerate(_grey_frames(6, (40, 56), 4095, np.uint16)):
        cv2.imwrite(str(tmp_path / f"img_{i:04d}.png"), f)
    return OpenCVCamera(OpenCVCameraConfig(source=str(tmp_path / "img_%04d.png"), bit_depth=16))


CAMERAS: dict[str, Callable] = {
    "sim-wfs": lambda tmp_path: SimShackHartmannCamera(SimulatedBench()),
    "sim-focal": lambda tmp_path: SimFocalCamera(SimulatedBench()),
    "replay": replay_camera,
    "opencv": opencv_camera,
}


@pytest.fixture(params=sorted(CAMERAS))
def camera(request, tmp_path) -> Iterator[Camera]:
    cam = CAMERAS[request.param](tmp_path)
    try:
        yield cam
    finally:
        cam.close()


def test_a_camera_refuses_to_grab_before_it_is_opened(camera):
    with pytest.raises(NotOpen):
        camera.grab()


def test_a_camera_gives_numbered_frames_of_its_sensor_and_bit_depth(camera):
    with camera:
        frames = [camera.grab() for _ in range(3)]
        rows, cols = camera.sensor_shape
        status = camera.status()
    for f in frames:
        assert f.pixels.shape == (rows, cols) and f.pixels.dtype in (np.uint8, np.uint16)
        assert int(f.pixels.max()) <= 2**camera.bit_depth - 1 and f.bit_depth == camera.bit_depth
    numbers = [f.frame_number for f in frames]
    assert numbers == list(range(numbers[0], numbers[0] + 3))
    assert status["frames"] == numbers[-1] and status["sensor"] == [rows, cols] and status["open"]


def test_a_camera_applies_its_settings_and_refuses_an_roi_beyond_the_sensor(camera):
    with camera:  # a file or a device may tell its sensor only once open
        rows, cols = camera.sensor_shape
        camera.configure(exposure_s=0.002, gain=1.0)
        roi = {"x": 2, "y": 4, "width": cols // 2, "height": rows // 2}
        camera.configure(roi=roi)
        f = camera.grab()
        assert f.exposure_s == 0.002 and f.pixels.shape == (rows // 2, cols // 2)
        before = camera.settings
        with pytest.raises(OutOfRange):
            camera.configure(roi={"x": cols - 4, "y": 0, "width": 16, "height": 16})
        with pytest.raises(OutOfRange):
            camera.configure(exposure_s=-1.0)
        assert camera.settings == before
