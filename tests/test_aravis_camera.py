"""The Aravis driver against Aravis's fake GigE Vision camera (`arv-fake-gv-camera-0.8`): real GVCP control
and GVSP streaming on loopback, no hardware.

Skipped where Aravis (aravis-python) or the fake camera (Debian's aravis-tools) is missing, unless
AOCTL_REQUIRE_ARAVIS=1 (as .ci/run sets it): then a missing stack fails the tests instead of hiding them.
The fake camera binds GigE Vision's port on 127.0.0.1, so one runs at a time."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import time

import numpy as np
import pytest

from drivers import testkit
from drivers.aravis_camera import AravisCamera, AravisCameraOptions, list_cameras, unpack
from drivers.camera import CameraSettings, Roi
from drivers.errors import DeviceDisconnected, DeviceError, DeviceFault, DeviceTimeout, OutOfRange
from drivers.ownership import DeviceBusy
from drivers.registry import make_camera

FAKE = "arv-fake-gv-camera-0.8"
SERIAL = "AOCTL01"


def _stack_missing() -> str | None:
    try:
        import aravis  # noqa: F401
    except (ImportError, ValueError):
        return "aravis-python not installed (pip install 'aoctl[aravis]')"
    if shutil.which(FAKE) is None:
        return f"{FAKE} not installed (Debian: apt install aravis-tools)"
    return None


# with the slow tests: each open asks Aravis's discovery, a second each (the README's command stays under 3 min)
needs_stack = pytest.mark.skipif(
    _stack_missing() is not None and os.environ.get("AOCTL_REQUIRE_ARAVIS") != "1",
    reason=str(_stack_missing()),
)


def start_fake(serial: str = SERIAL) -> subprocess.Popen:
    """The fake camera on loopback, once Aravis's discovery finds it."""
    fake = subprocess.Popen([FAKE, "-i", "127.0.0.1", "-s", serial], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        if any(c["serial"] == serial for c in list_cameras()):
            return fake
        if fake.poll() is not None:
            raise RuntimeError(f"{FAKE} exited with {fake.returncode}")
        time.sleep(0.2)
    fake.kill()
    raise RuntimeError(f"{FAKE} -s {serial} not found by Aravis within 20 s")


@pytest.fixture(scope="module")
def fake_camera():
    fake = start_fake()
    yield fake
    fake.kill()
    fake.wait()


def camera(**options) -> AravisCamera:
    roi = Roi(x=0, y=0, width=256, height=192)  # the fake's 2048 x 2048 Mono16 sensor is slow to stream
    return AravisCamera(AravisCameraOptions(serial_number=SERIAL, **options), CameraSettings(exposure_s=0.002, roi=roi))


@needs_stack
@pytest.mark.slow
def test_the_fake_camera_is_listed_with_its_serial(fake_camera):
    found = [c for c in list_cameras() if c["serial"] == SERIAL]
    assert found and found[0]["stack"] == "aravis" and found[0]["vendor"] == "Aravis"
    assert found[0]["interface"] == "GigEVision 127.0.0.1"


@needs_stack
@pytest.mark.slow
def test_frames_come_in_the_cameras_deepest_mono_format_with_its_stamps(fake_camera):
    with camera() as cam:
        assert cam.bit_depth == 16 and cam.status()["pixel_format"] == "Mono16"  # the fake has Mono8 and Mono16
        first, second = cam.grab(), cam.grab()
        assert first.pixels.shape == cam.frame_shape == (192, 256) and first.pixels.dtype == np.uint16
        assert second.device_frame_number == first.device_frame_number + 1  # the camera's frame ids
        assert second.device_timestamp > first.device_timestamp > 0 and abs(first.exposure_s - 0.002) < 1e-9
        assert first.pixels.std() > 0  # the fake's test pattern, not an empty buffer
        assert cam.status()["dropped"] == 0 and cam.status()["incomplete"] == 0


@needs_stack
@pytest.mark.slow
def test_pixel_format_exposure_gain_and_roi_reach_the_camera(fake_camera):
    with camera(pixel_format="Mono8") as cam:
        cam.configure(exposure_s=0.005, gain=2.0, roi=Roi(x=16, y=8, width=320, height=240))
        frame = cam.grab()
        assert frame.pixels.shape == (240, 320) and frame.pixels.dtype == np.uint8 and cam.bit_depth == 8
        assert abs(frame.exposure_s - 0.005) < 1e-9 and abs(cam._cam.get_exposure_time() - 5000.0) < 1e-6
        region = cam._cam.get_region()
        assert (region.x, region.y, region.width, region.height) == (16, 8, 320, 240)
        assert abs(cam._cam.get_gain() - 20 * np.log10(2.0)) < 0.1  # dB


@needs_stack
@pytest.mark.slow
def test_a_request_the_camera_cannot_meet_is_refused_with_its_limits(fake_camera):
    with camera() as cam:
        with pytest.raises(OutOfRange, match=r"exposure \(us\) 2e\+07 is outside its \[10, 1e\+07\]"):
            cam.configure(exposure_s=20.0)
        with pytest.raises(OutOfRange, match=r"gain \(dB\)"):
            cam.configure(gain=1e6)
        assert cam.grab().pixels.size  # a refused request leaves the camera working
    with pytest.raises(OutOfRange, match="no pixel format Mono12: Mono8, Mono16"):
        camera(pixel_format="Mono12").open()
    with pytest.raises(OutOfRange, match="no trigger source Line7: Line0, Software"):
        AravisCamera(AravisCameraOptions(serial_number=SERIAL, trigger_line="Line7"),
                     CameraSettings(trigger="hardware")).open()  # fmt: skip


@needs_stack
@pytest.mark.slow
def test_binning_shrinks_the_sensor_within_the_cameras_range(fake_camera):
    with AravisCamera(AravisCameraOptions(serial_number=SERIAL, binning=2), CameraSettings(exposure_s=0.002)) as cam:
        assert cam.sensor_shape == (1024, 1024) and tuple(cam._cam.get_binning()) == (2, 2)
        cam.configure(roi=Roi(x=0, y=0, width=128, height=96))
        assert cam.grab().pixels.shape == (96, 128)


@needs_stack
@pytest.mark.slow
def test_a_camera_is_one_processs_and_an_absent_one_is_said(fake_camera):
    with camera():
        with pytest.raises(DeviceBusy, match=f"camera {SERIAL} is held by another process"):
            camera().open()
    with pytest.raises(DeviceDisconnected, match="no camera NOSUCH found by Aravis"):
        AravisCamera(AravisCameraOptions(serial_number="NOSUCH")).open()


@needs_stack
@pytest.mark.slow
def test_the_config_and_aoctl_cameras_name_it_like_any_driver(fake_camera, capsys):
    from aoctl.cli.main import main

    with make_camera("aravis", {"serial_number": SERIAL, "pixel_format": "Mono8"}) as cam:
        cam.configure(roi={"x": 0, "y": 0, "width": 64, "height": 64})
        assert cam.grab().pixels.dtype == np.uint8
    assert main(["cameras", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert any(c["stack"] == "aravis" and c["serial"] == SERIAL for c in doc["cameras"])


@needs_stack
@pytest.mark.slow
@pytest.mark.parametrize("check", testkit.CAMERA_CHECKS, ids=lambda c: c.__name__)
def test_the_driver_kit_passes(fake_camera, check):
    settings = CameraSettings(exposure_s=0.002)
    testkit.run(check, lambda: AravisCamera(AravisCameraOptions(serial_number=SERIAL), settings))


@needs_stack
@pytest.mark.slow  # seconds of GigE Vision timeouts; last of the camera tests: it kills the module's fake camera
def test_a_camera_that_drops_off_the_network_is_said_and_opened_again_when_back(fake_camera):
    fake = fake_camera
    with camera() as cam:
        assert cam.grab().device_frame_number is not None
        fake.send_signal(signal.SIGKILL)
        fake.wait()
        # said within 20 grabs of 1 s: a timeout or two first, then the discovery says it is gone (Aravis's own
        # heartbeat would take about 25 s)
        with pytest.raises(DeviceDisconnected, match=f"camera {SERIAL} is gone"):
            for _ in range(20):
                try:
                    cam.grab(timeout_s=1.0)
                except DeviceDisconnected:
                    raise
                except DeviceError:
                    continue
        back = start_fake()
        try:
            frame = cam.grab(timeout_s=2.0)  # the same camera, opened again with its settings
            assert frame.pixels.shape == (192, 256) and cam.status()["reopened"] == 1
        finally:
            back.kill()
            back.wait()


@needs_stack
@pytest.mark.slow  # its own fake camera, after the module's
def test_the_driver_kits_camera_that_stops_is_the_fake_camera_killed_and_restarted():
    fake = [start_fake("AOCTLKIT")]

    @contextlib.contextmanager
    def killed(cam):
        fake[0].kill()
        fake[0].wait()
        try:
            yield
        finally:
            fake[0] = start_fake("AOCTLKIT")

    settings = CameraSettings(exposure_s=0.002, roi=Roi(x=0, y=0, width=256, height=192))
    try:
        for check in testkit.CAMERA_FAULT_CHECKS:
            testkit.run_fault(check, lambda: AravisCamera(AravisCameraOptions(serial_number="AOCTLKIT"), settings),
                              killed)  # fmt: skip
    finally:
        fake[0].kill()
        fake[0].wait()


@needs_stack
@pytest.mark.slow  # its own fake camera, after the module's
def test_lost_packets_make_incomplete_frames_that_are_counted_never_passed_on():
    """The fake camera loses 1 % of its stream packets: a frame missing any is counted and refused, and every frame
    passed on is whole.  (A frame whose leader was lost never arrives: the fake streams on, so that shows as a gap
    in the frame ids, counted dropped, not as a timeout.)"""
    fake = subprocess.Popen([FAKE, "-i", "127.0.0.1", "-s", "AOLOSS", "-r", "10"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        time.sleep(1.0)
        whole = incomplete = late = 0
        settings = CameraSettings(roi=Roi(x=0, y=0, width=256, height=192))
        with AravisCamera(AravisCameraOptions(serial_number="AOLOSS"), settings) as cam:
            for _ in range(40):
                try:
                    frame = cam.grab(timeout_s=3.0)
                except DeviceTimeout:  # its leader or trailer lost: the frame never completed
                    late += 1
                    continue
                except DeviceFault as e:
                    assert "incomplete frame" in str(e)
                    incomplete += 1
                    continue
                assert frame.pixels.shape == (192, 256)
                whole += 1
            s = cam.status()
        assert whole > 0 and incomplete > 0 and s["incomplete"] == incomplete and whole + incomplete + late == 40
    finally:
        fake.kill()
        fake.wait()


def _bits(values, width: int) -> bytes:
    """Pixels as PFNC's LSB-first bit stream: pixel k's bit b at stream bit k * width + b."""
    stream = 0
    for k, v in enumerate(values):
        stream |= int(v) << (k * width)
    return stream.to_bytes((len(values) * width + 7) // 8, "little")


def test_packed_formats_are_unpacked_as_the_standards_lay_them_out():
    rng = np.random.default_rng(1)
    p12 = rng.integers(0, 4096, 12, dtype=np.uint16)
    assert np.array_equal(unpack(_bits(p12, 12), "Mono12p", (3, 4)), p12.reshape(3, 4))
    p10 = rng.integers(0, 1024, 8, dtype=np.uint16)
    assert np.array_equal(unpack(_bits(p10, 10), "Mono10p", (2, 4)), p10.reshape(2, 4))
    # GigE Vision's Mono12Packed: byte 0 = p0's bits 11..4, byte 1 = p1's 3..0 << 4 | p0's 3..0, byte 2 = p1's 11..4
    packed = bytearray()
    for a, b in p12.reshape(-1, 2):
        packed += bytes([a >> 4, (b & 0xF) << 4 | (a & 0xF), b >> 4])
    assert np.array_equal(unpack(bytes(packed), "Mono12Packed", (3, 4)), p12.reshape(3, 4))
    words = rng.integers(0, 65536, 6, dtype=np.uint16)
    assert np.array_equal(unpack(words.astype("<u2").tobytes(), "Mono16", (2, 3)), words.reshape(2, 3))
    with pytest.raises(DeviceError, match="short"):
        unpack(b"\x00" * 5, "Mono16", (2, 3))
