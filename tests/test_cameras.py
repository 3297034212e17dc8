"""Camera drivers on real files (OpenCV video and image sequences, replay), the registry, the assembly."""

import cv2
import numpy as np
import pytest
import tifffile

from aoctl.config import CameraDeviceSettings, Config, MirrorSettings, load_config
from aoctl.core.errors import InputError
from aoctl.devices import open_devices
from drivers.cameras import OpenCVCamera, OpenCVCameraOptions, ReplayCamera, ReplayCameraOptions
from drivers.errors import DeviceDisconnected, DeviceTimeout, OutOfRange
from drivers.registry import make_camera, make_mirror
from drivers.safety_limits import SafetyLimits


def frames(n=5, shape=(48, 64), dtype=np.uint8):
    top = 255 if dtype == np.uint8 else 4095
    return [np.full(shape, (i + 1) * top // (n + 1), dtype) for i in range(n)]


def test_opencv_camera_reads_a_generated_video(tmp_path):
    path = str(tmp_path / "spots.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48), isColor=True)
    for f in frames():
        writer.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    writer.release()
    with OpenCVCamera(OpenCVCameraOptions(source=path)) as cam:
        cam.configure(exposure_s=0.002, gain=2.0)
        got = [cam.grab() for _ in range(5)]
        with pytest.raises(DeviceTimeout, match="no frame"):
            cam.grab()
    assert [g.frame_number for g in got] == [1, 2, 3, 4, 5]
    assert all(g.pixels.shape == (48, 64) and g.pixels.dtype == np.uint8 for g in got)
    means = [float(g.pixels.mean()) for g in got]
    assert np.all(np.diff(means) > 20)  # the frames in order (JPEG keeps flat grey levels within a few ADU)
    assert got[0].exposure_s == 0.002 and got[0].gain == 2.0 and got[0].bit_depth == 8


def test_opencv_camera_reads_a_16_bit_image_sequence_with_roi(tmp_path):
    for i, f in enumerate(frames(3, dtype=np.uint16)):
        cv2.imwrite(str(tmp_path / f"img_{i:04d}.png"), f)
    cfg = OpenCVCameraOptions(source=str(tmp_path / "img_%04d.png"), bit_depth=16)
    with OpenCVCamera(cfg) as cam:
        cam.configure(roi={"x": 8, "y": 4, "width": 16, "height": 10})
        g = cam.grab()
        with pytest.raises(OutOfRange, match="exceeds"):
            cam.configure(roi={"x": 60, "y": 0, "width": 16, "height": 10})
    assert g.pixels.shape == (10, 16) and g.pixels.dtype == np.uint16 and int(g.pixels[0, 0]) == 1023


def test_opencv_missing_source():
    with pytest.raises(DeviceDisconnected, match="cannot open"):
        OpenCVCamera(OpenCVCameraOptions(source="/nonexistent/video.avi")).open()


def test_replay_camera_from_a_folder_and_an_npz(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(frames(3, dtype=np.uint16)):
        tifffile.imwrite(folder / f"{i:03d}.tif", f)
    with ReplayCamera(ReplayCameraOptions(path=str(folder), loop=False)) as cam:
        values = [int(cam.grab().pixels[0, 0]) for _ in range(3)]
        with pytest.raises(DeviceTimeout, match="no frames left"):
            cam.grab()
    assert values == [1023, 2047, 3071] and cam.bit_depth == 16
    np.savez(tmp_path / "rec.npz", frames=np.stack(frames(2)))
    with ReplayCamera(ReplayCameraOptions(path=str(tmp_path / "rec.npz"))) as cam:
        got = [int(cam.grab().pixels[0, 0]) for _ in range(3)]
    assert got == [85, 170, 85] and cam.bit_depth == 8  # loops
    np.savez(tmp_path / "bad.npz", images=np.zeros((2, 4, 4)))
    with pytest.raises(InputError, match="needs an array 'frames'"):
        ReplayCamera(ReplayCameraOptions(path=str(tmp_path / "bad.npz"))).open()


def test_registry_builds_drivers_by_name_and_refuses_unknown_ones(tmp_path):
    from drivers.mirror import ElectrodeLayout

    np.savez(tmp_path / "rec.npz", frames=np.stack(frames(2)))
    assert isinstance(make_camera("replay", {"path": str(tmp_path / "rec.npz")}), ReplayCamera)
    with pytest.raises(InputError, match="no driver 'acme'"):
        make_camera("acme", {})
    with pytest.raises(InputError, match="camera replay: path"):
        make_camera("replay", {})
    with pytest.raises(InputError, match="mirror hv-serial: baudrate"):
        make_mirror("hv-serial", {"baudrate": -1}, ElectrodeLayout())
    from drivers.errors import DeviceError

    with pytest.raises((DeviceError, InputError), match="harvesters|no such GenTL producer"):
        make_camera("genicam", {"producer": "/none.cti"}).open()


def test_config_opens_the_simulated_bench_and_refuses_bad_devices(tmp_path):
    cfg = Config()
    with open_devices(cfg) as dev:
        dev.channels.set("flat", np.full(dev.mirror.n_electrodes, 5.0))
        assert np.allclose(dev.bench.volts, 5.0)
        assert dev.wfs_camera.grab().pixels.shape == (1024, 1024)
        assert dev.focal_camera.grab().pixels.shape == (128, 128)
    assert np.allclose(dev.bench.volts, 0.0)  # closed: safe state
    bad = tmp_path / "c.toml"
    bad.write_text("[mirror.safety]\nmax_v = 5000.0\n")
    with pytest.raises(InputError, match="exceed the driver's range"):
        open_devices(load_config(bad))
    bad.write_text("[mirror.safety]\nmin_v = 10.0\nmax_v = 5.0\n")
    with pytest.raises(InputError, match="min_v must be below max_v"):
        load_config(bad)
    mixed = Config(
        mirror=MirrorSettings(safety=SafetyLimits(step_interval_s=0)),
        wfs_camera=CameraDeviceSettings(driver="replay", options={"path": str(tmp_path / "missing")}),
    )
    with pytest.raises(InputError, match="mixes real devices"):
        open_devices(mixed)
    with pytest.raises(InputError, match="missing"):
        open_devices(mixed.model_copy(update={"allow_simulated_with_real": True}))


def test_a_v4l2_camera_is_claimed_by_its_node_and_a_file_source_is_nobodys(tmp_path):
    from drivers.cameras import v4l2_node
    from drivers.ownership import DeviceBusy, DeviceClaim

    assert v4l2_node(7) == "/dev/video7" and v4l2_node(str(tmp_path / "x.avi")) is None
    with DeviceClaim.by_name("camera-v4l2-/dev/video7", "camera /dev/video7"):
        with pytest.raises(DeviceBusy, match="camera /dev/video7 is held"):
            OpenCVCamera(OpenCVCameraOptions(source=7)).open()
    # free again, and no such camera here: said, and the claim let go with it
    cam = OpenCVCamera(OpenCVCameraOptions(source=7))
    with pytest.raises(DeviceDisconnected, match="cannot open camera source 7"):
        cam.open()
    assert cam._claim is None
    DeviceClaim.by_name("camera-v4l2-/dev/video7", "camera /dev/video7").release()  # nobody kept it
