"""The genicam driver against a real GenTL producer: the simulated one (`viky.cti`, three free-running
cameras with Mono8 and RGBa8 and no exposure, gain or trigger) that EMVA's `genicam` package ships with
harvesters, no hardware.

Skipped where harvesters is not installed, unless AOCTL_REQUIRE_GENICAM=1 (as .ci/run sets it): then a
missing stack fails the tests instead of hiding them."""

from __future__ import annotations

import json
import os
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

try:
    with warnings.catch_warnings():  # harvesters' import sets the process's warning filters
        import genicam
        import harvesters.core  # noqa: F401
except ImportError:
    if os.environ.get("AOCTL_REQUIRE_GENICAM") == "1":
        raise
    pytest.skip("harvesters not installed (pip install 'aoctl[genicam]')", allow_module_level=True)

from drivers import testkit
from drivers.camera import CameraSettings, Roi
from drivers.errors import DeviceDisconnected, DeviceFault, OutOfRange
from drivers.genicam_camera import GenICamCamera, GenICamCameraOptions, list_cameras
from drivers.ownership import DeviceBusy
from drivers.registry import make_camera

VIKY = str(Path(genicam.__file__).parent / "viky.cti")
ROI = Roi(width=128, height=112)


def camera(serial: str = "1", **options) -> GenICamCamera:
    """A Viky camera; it has no exposure or gain control, which the options say."""
    return GenICamCamera(
        GenICamCameraOptions(producer=VIKY, serial_number=serial, exposure_node="", gain_node="", **options),
        CameraSettings(roi=ROI),
    )


def test_the_producers_cameras_are_listed_with_their_serials():
    found = list_cameras([VIKY])
    assert [c["serial"] for c in found] == ["0", "1", "2"]
    assert all(c["stack"] == "genicam" and c["model"] == "Viky" and "viky.cti" in c["interface"] for c in found)


def test_frames_in_the_deepest_mono_format_with_the_producers_frame_ids():
    with camera() as cam:
        assert cam.pixel_format == "Mono8" and cam.bit_depth == 8  # RGBa8 is not mono
        assert cam.sensor_shape == (800, 800)
        first, second = cam.grab(), cam.grab()
        assert first.pixels.shape == (112, 128) == cam.frame_shape and first.pixels.dtype == np.uint8
        assert first.pixels.max() > 0  # the ball, not an empty buffer
        assert second.device_frame_number > first.device_frame_number
        assert first.device_timestamp is None  # this producer gives none; the driver does not make one up
        assert cam.status()["dropped"] == 0 and cam.status()["incomplete"] == 0


def test_a_free_running_camera_never_returns_a_frame_that_began_before_the_grab():
    """No software trigger: the frames the producer held, and the one under way, are let go."""
    with camera() as cam:
        before = cam.grab().device_frame_number
        time.sleep(0.3)  # the camera runs on at 20 frames/s: frames pile up in the producer's buffers
        after = cam.grab().device_frame_number
        assert after >= before + 2  # not the next held one (before + 1)
        assert cam.status()["dropped"] == 0  # frames let go on purpose are not dropped ones


def test_what_the_camera_cannot_do_is_refused_with_its_limits_and_names():
    with pytest.raises(OutOfRange, match="camera 1 has no ExposureTime: it cannot set exposure"):
        GenICamCamera(GenICamCameraOptions(producer=VIKY, serial_number="1")).open()
    with pytest.raises(OutOfRange, match="no pixel format Mono12: Mono8"):
        camera(pixel_format="Mono12").open()
    with pytest.raises(OutOfRange, match="has no BinningHorizontal"):
        camera(binning=2).open()
    with camera() as cam:
        with pytest.raises(OutOfRange, match=r"has no exposure control \(exposure_s stays 0.001\)"):
            cam.configure(exposure_s=0.01)
        with pytest.raises(OutOfRange, match=r"ROI width 96 must lie in \[100, 800\] in steps of 1"):
            cam.configure(roi=Roi(width=96, height=112))
        with pytest.raises(OutOfRange, match="has no TriggerSelector: it cannot set a trigger"):
            cam.configure(trigger="hardware")
        with pytest.raises(OutOfRange, match="has no OffsetX: it cannot set ROI x"):
            cam.configure(roi=Roi(x=100, y=50, width=200, height=150))  # its size is set before the offset
        assert cam.grab().pixels.shape == (112, 128)  # still as it was, the size that was set part-way undone
        cam.configure(roi=Roi(width=200, height=150))
        assert cam.grab().pixels.shape == (150, 200)


def test_two_cameras_of_one_producer_in_one_process_and_each_claimed_by_its_serial():
    with camera("1") as first, camera("2") as second:
        assert first.grab().pixels.shape == second.grab().pixels.shape == (112, 128)
        with pytest.raises(DeviceBusy, match="GenICam camera 1 is held"):
            camera("1").open()
    with camera("1") as again:  # let go on close
        assert again.grab().pixels.size
    with pytest.raises(DeviceDisconnected, match="no GenICam camera 7 found"):
        camera("7").open()
    with pytest.raises(DeviceFault, match="lists 3 cameras \\(0, 1, 2\\): give serial_number"):
        GenICamCamera(GenICamCameraOptions(producer=VIKY, exposure_node="", gain_node="")).open()
    with pytest.raises(DeviceFault, match="no such GenTL producer"):
        GenICamCamera(GenICamCameraOptions(producer="/nowhere/x.cti")).open()


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_the_config_names_it_and_aoctl_cameras_asks_the_producer(capsys):
    from aoctl.cli.main import main

    cam = make_camera("genicam", {"producer": VIKY, "serial_number": "0", "exposure_node": "", "gain_node": ""})
    with cam:
        assert cam.grab().pixels.dtype == np.uint8 and cam.status()["serial"] == "0"
    assert main(["cameras", "--json", "--cti", VIKY]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert {"0", "1", "2"} <= {c["serial"] for c in doc["cameras"] if c["stack"] == "genicam"}


LIFECYCLE = (testkit.camera_refuses_to_grab_before_it_is_opened, testkit.camera_opens_and_closes_in_any_order)


@pytest.mark.slow  # seconds: the README's command stays under 3 min
@pytest.mark.parametrize("check", LIFECYCLE, ids=lambda c: c.__name__)
def test_the_driver_kits_lifecycle_checks_pass(check):
    """The kit's other checks set exposures, which this producer's cameras cannot: those are refusals above."""
    testkit.run(check, lambda: GenICamCamera(GenICamCameraOptions(producer=VIKY, serial_number="1", exposure_node="",
                                                                  gain_node="")))  # fmt: skip
