"""The pylon driver against pylon's own camera emulation (PYLON_CAMEMU): the real pylon stack, no hardware.

Skipped where pypylon is not installed, unless AOCTL_REQUIRE_PYLON=1 (as .ci/run sets it): then a
missing stack fails the test instead of hiding it."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("PYLON_CAMEMU", "2")  # read by pylon when it first enumerates: before the import
try:
    import pypylon  # noqa: F401
except ImportError:
    if os.environ.get("AOCTL_REQUIRE_PYLON") == "1":
        raise
    pytest.skip("pypylon not installed (pip install 'aoctl[pylon]')", allow_module_level=True)

from drivers import testkit
from drivers.camera import CameraSettings, Roi
from drivers.errors import DeviceDisconnected, OutOfRange
from drivers.ownership import DeviceBusy
from drivers.pylon_camera import PylonCamera, PylonCameraOptions, list_cameras
from drivers.registry import make_camera

SERIAL = "0815-0000"


def camera(**options) -> PylonCamera:
    return PylonCamera(PylonCameraOptions(serial_number=SERIAL, **options), CameraSettings(exposure_s=0.002))


def test_the_emulated_cameras_are_listed_with_their_serials():
    found = list_cameras()
    assert {"0815-0000", "0815-0001"} <= {c["serial"] for c in found}
    assert all(c["stack"] == "pylon" and c["vendor"] == "Basler" for c in found)


def test_frames_come_in_the_cameras_deepest_mono_format_with_its_stamps():
    with camera() as cam:
        assert cam.bit_depth == 16 and cam.status()["pixel_format"] == "Mono16"
        first, second = cam.grab(), cam.grab()
        assert first.pixels.shape == cam.frame_shape == cam.sensor_shape and first.pixels.dtype == np.uint16
        assert second.device_frame_number == first.device_frame_number + 1  # the camera's block ids
        assert first.device_timestamp is not None and abs(first.exposure_s - 0.002) < 1e-6
        assert cam.status()["dropped"] == 0 and cam.status()["incomplete"] == 0


def test_pixel_format_exposure_gain_and_roi_reach_the_camera():
    with camera(pixel_format="Mono12") as cam:
        cam.configure(exposure_s=0.005, gain=2.0, roi=Roi(x=16, y=8, width=320, height=240))
        frame = cam.grab()
        assert frame.pixels.shape == (240, 320) and frame.pixels.max() <= 4095 and cam.bit_depth == 12
        assert abs(frame.exposure_s - 0.005) < 1e-6
        assert abs(cam._node("Gain").GetValue() - 20 * np.log10(2.0)) < 0.01  # dB
        assert cam._node("OffsetX").GetValue() == 16 and cam._node("Height").GetValue() == 240


def test_binning_shrinks_the_sensor_and_its_frames_within_the_cameras_range():
    with camera() as whole:
        rows, cols = whole.sensor_shape
    with camera(binning=2) as binned:
        assert binned.sensor_shape == (rows // 2, cols // 2) and binned.grab().pixels.shape == (rows // 2, cols // 2)
        assert binned._node("BinningHorizontal").GetValue() == 2 and binned._node("BinningVertical").GetValue() == 2
    with pytest.raises(OutOfRange, match=r"binning 8 must lie in \[1, 4\]"):
        camera(binning=8).open()


def test_a_request_the_camera_cannot_meet_is_refused_with_its_limits():
    with camera() as cam:
        with pytest.raises(OutOfRange, match=r"exposure \(us\) .* outside its \[1, 1e\+07\]"):
            cam.configure(exposure_s=20.0)
        with pytest.raises(OutOfRange, match="gain"):
            cam.configure(gain=1e6)
    with pytest.raises(OutOfRange, match="no pixel format Mono12p: Mono8, Mono10, Mono12, Mono16"):
        camera(pixel_format="Mono12p").open()


def test_a_camera_is_one_processs_and_an_absent_one_is_said():
    with camera() as cam:
        with pytest.raises(DeviceBusy, match=f"Basler camera {SERIAL} is held by another process"):
            camera().open()
        other = PylonCamera(PylonCameraOptions(serial_number="0815-0001"))
        with other:  # the other camera is not blocked
            assert other.grab().pixels.size
        assert cam.grab().pixels.size
    with pytest.raises(DeviceDisconnected, match="no Basler camera 9999 found"):
        PylonCamera(PylonCameraOptions(serial_number="9999")).open()


def test_the_config_names_it_like_any_driver():
    cam = make_camera("pylon", {"serial_number": SERIAL, "pixel_format": "Mono8"})
    with cam:
        assert cam.grab().pixels.dtype == np.uint8 and cam.bit_depth == 8


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_aoctl_cameras_lists_the_emulated_cameras_and_says_how_to_get_the_other_stacks(capsys):
    from aoctl.cli.main import main

    assert main(["cameras", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert {"0815-0000", "0815-0001"} <= {c["serial"] for c in doc["cameras"] if c["stack"] == "pylon"}
    genicam = [m for m in doc["missing"] if m["stack"] == "genicam"]
    assert genicam and ("aoctl[genicam]" in genicam[0]["install"] or "--cti" in genicam[0]["install"])
    assert main(["cameras"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split()[:4] == ["stack", "vendor", "model", "serial"]
    assert any("0815-0001" in line for line in table[1:])


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_aoctl_grab_writes_frames_at_the_cameras_bit_depth_with_what_it_reported(tmp_path, capsys):
    from aoctl.cli.main import main
    from calibration.dataset import from_image_files

    out = tmp_path / "frames"
    args = ["grab", "--camera", SERIAL, "--count", "3", "--roi", "16,8,64,48", "--pixel-format", "Mono12",
            "--exposure-us", "2000", "-o", str(out)]  # fmt: skip
    assert main(args) == 0
    record = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    assert [r["file"] for r in record] == ["frame_0000.tiff", "frame_0001.tiff", "frame_0002.tiff"]
    assert [r["frame_id"] - record[0]["frame_id"] for r in record] == [0, 1, 2]  # the camera's own ids
    assert all(
        r["roi"] == [16, 8, 64, 48] and r["pixel_format"] == "Mono12" and r["exposure_us"] == 2000 for r in record
    )
    assert all(r["dropped_before"] == 0 for r in record)
    data = from_image_files([out / r["file"] for r in record], [-0.5, 0.0, 0.5], 0.25, "intensity")
    assert data.images.shape == (1, 3, 48, 64) and 0 < data.images.max() <= 4095  # 12 bits, not rescaled
    assert main(args) == 2 and "not an empty directory" in capsys.readouterr().err  # nothing overwritten
    assert main(["grab", "--camera", "nope", "--count", "1", "-o", str(tmp_path / "x")]) == 2


@pytest.mark.parametrize("pixel_format", ["Mono8", "Mono12", "Mono16"])
def test_an_emulated_camera_plays_given_pixels_back_exactly(pixel_format):
    rng = np.random.default_rng(1)
    with camera(pixel_format=pixel_format) as cam:
        cam.configure(roi=Roi(width=96, height=64))
        for _ in range(2):  # a second image replaces the first
            shown = rng.integers(0, 2**cam.bit_depth, (64, 96))
            cam.play(shown)
            frame = cam.grab()
            assert np.array_equal(frame.pixels, shown) and frame.device_timestamp is not None
        with pytest.raises(OutOfRange, match=r"playback needs a \(64, 96\) frame"):
            cam.play(np.zeros((64, 95)))
        with pytest.raises(OutOfRange, match="playback needs"):
            cam.play(np.full((64, 96), 2**cam.bit_depth))


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_a_simulated_cameras_frames_come_through_pylon_unchanged():
    from aoctl.devices import open_devices
    from sim.playback import PlayedCamera
    from tests.bench_rig import config

    with open_devices(config()) as dev:
        rendered = dev.focal_camera
        made = []
        grab = rendered.grab
        rendered.grab = lambda timeout_s=2.0: made.append(grab(timeout_s)) or made[-1]
        with PlayedCamera(rendered, camera(pixel_format="Mono12")) as played:
            played.configure(exposure_s=0.002)
            frames = [played.grab() for _ in range(3)]
            assert played.status()["through"]["serial"] == SERIAL
        assert len(made) == 3
        for got, want in zip(frames, made, strict=True):
            assert np.array_equal(got.pixels, want.pixels) and got.bit_depth == 12 and got.exposure_s == 0.002
            assert got.device_timestamp is not None  # pylon's stamp, not the simulator's
        assert frames[0].pixels.max() > 100  # the spot, not an empty frame


@pytest.mark.slow  # a whole (two-iteration) calibration
def test_a_calibration_runs_on_simulated_frames_played_through_an_emulated_camera(tmp_path):
    from aoctl.control.calibrate import Calibration
    from aoctl.devices import open_devices
    from aoctl.session import build_loop, build_reconstructor
    from sim.playback import PlayedCamera
    from tests.bench_rig import config

    cfg = config()
    assert cfg.calibration.register_focal and cfg.calibration.auto_exposure  # both work through the stack
    with open_devices(cfg) as dev, PlayedCamera(dev.focal_camera, camera(pixel_format="Mono12")) as focal:
        loop = build_loop(dev, cfg)
        loop.measure_interaction_matrix()
        loop.converge(40)
        cal = Calibration(loop, focal, build_reconstructor(cfg, (128, 128)), cfg.calibration, tmp_path / "run",
                          truth=dev.truth)  # fmt: skip
        result = cal.run()
        through = focal.status()["through"]
    assert result.initial_true_strehl < 0.6 < result.iterations[-1].true_strehl
    assert through["frames"] == focal.status()["frames"] > 10  # every frame came through pylon
    assert through["dropped"] == 0 and through["incomplete"] == 0


class _Removed:
    """pylon's camera object as it behaves once the camera is unplugged: removed, and every grab raises
    (the emulation cannot be unplugged; this is the SDK's edge, the rest is the real stack)."""

    def __init__(self, cam):
        self._cam = cam

    def IsCameraDeviceRemoved(self):  # noqa: N802 - pylon's name
        return True

    def RetrieveResult(self, *args):  # noqa: N802
        raise RuntimeError("Device has been removed from the PC")

    def __getattr__(self, name):
        return getattr(self._cam, name)


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_a_camera_gone_is_said_and_opened_again_with_its_settings_once_it_answers(monkeypatch):
    with camera(pixel_format="Mono12") as cam:
        cam.configure(roi=Roi(width=64, height=48))
        cam.grab()
        cam._cam = _Removed(cam._cam)
        with pytest.raises(DeviceDisconnected, match="is gone .*the next grab opens it again"):
            cam.grab()
        real_find = cam._find
        monkeypatch.setattr(cam, "_find", lambda pylon: (_ for _ in ()).throw(DeviceDisconnected("no camera")))
        with pytest.raises(DeviceDisconnected, match="pylon camera 0815-0000 is gone; waiting for it to answer"):
            cam.grab()  # still away
        with pytest.raises(DeviceBusy):
            camera().open()  # the claim is kept while it is away
        monkeypatch.setattr(cam, "_find", real_find)
        frame = cam.grab()  # back: opened again, its settings with it
        assert frame.pixels.shape == (48, 64) and frame.pixels.max() <= 4095
        assert cam.status()["reopened"] == 1
    with camera() as again:  # and let go on close
        assert again.grab().pixels.size


@pytest.mark.slow  # seconds: the README's command stays under 3 min
@pytest.mark.parametrize("check", testkit.CAMERA_CHECKS, ids=lambda c: c.__name__)
def test_the_driver_kit_passes(check):
    testkit.run(check, lambda: PylonCamera(PylonCameraOptions(serial_number=SERIAL)))
