"""What the calibration measures instead of assuming: the WFS beam and lattice on a frame, the focal
camera's map through the loop, frames only after the mirror settled, and ROI frames."""

from __future__ import annotations

import time

import numpy as np
import pytest

from aoctl.config import Config
from aoctl.control.calibrate import Calibration, model_shape
from aoctl.control.settle import MAX_DISCARDS, grab_settled
from aoctl.control.wfs import grid_subapertures
from aoctl.control.wfs_pupil import find_pupil
from aoctl.core.errors import InputError
from aoctl.devices import open_devices
from aoctl.session import build_loop
from drivers.camera import Camera, RawFrame, Roi
from drivers.errors import DeviceTimeout
from drivers.safety import SafeMirror
from drivers.safety_limits import SafetyLimits
from drivers.wfs_geometry import WfsGeometry
from sim.bench import SimulatedBench
from sim.devices import SimMirror, SimShackHartmannCamera
from sim.settings import BenchSettings, WfsSettings
from tests.bench_rig import config


@pytest.mark.parametrize(
    "offset", [(13.3, -20.7)] + [pytest.param(o, marks=pytest.mark.slow) for o in ((0.0, 0.0), (-31.0, 8.4))]
)
def test_the_wfs_beam_and_lattice_are_found_where_the_simulator_put_them(offset):
    bench = SimulatedBench(BenchSettings(wfs=WfsSettings(beam_offset_px=offset, bias_adu=30.0)))
    with SimShackHartmannCamera(bench) as cam:
        frame = cam.grab().pixels
    g = bench.wfs_geometry
    pupil = find_pupil(frame, g)
    centre = np.array([512.0, 512.0]) + offset
    assert np.abs(np.array(pupil.centre_px) - centre).max() < 0.5
    assert abs(pupil.radius_px / g.beam_radius_px - 1) < 0.02
    sub = grid_subapertures(g, frame.shape, pupil.centre_px, pupil.lenslet_px)
    spots = bench.wfs.spot_positions_um() / g.pixel_um  # the simulator's own flat-wavefront spots
    nearest = np.min(np.linalg.norm(sub.reference_px[:, None] - spots[None], axis=2), axis=1)
    lit = np.hypot(*sub.pupil_yx.T) < 0.95
    # within the mean tilt of the bench's aberration (it shifts every spot alike), never a lenslet off
    assert np.median(nearest[lit]) < 0.2 and nearest[lit].max() < 0.5
    covered = np.min(np.linalg.norm(spots[:, None] - sub.reference_px[None], axis=2), axis=1)
    assert covered.max() < 0.5  # every lit lenslet has its subaperture (and barely touched ones are listed too)


def test_a_wfs_frame_without_a_lattice_or_of_another_beam_is_refused():
    g = WfsGeometry()
    rng = np.random.default_rng(0)
    with pytest.raises(InputError, match="no light"):
        find_pupil(np.zeros((256, 256)), g)
    with pytest.raises(InputError, match="no lenslet lattice"):
        find_pupil(rng.poisson(50, (1024, 1024)).astype(float) + np.hypot(*np.mgrid[-512:512, -512:512]) < 400, g)
    bench = SimulatedBench()
    with SimShackHartmannCamera(bench) as cam:
        frame = cam.grab().pixels
    with pytest.raises(InputError, match="radius"):
        find_pupil(frame, g.model_copy(update={"beam_mm": 3.0}))


class BufferedCamera(Camera):
    """A free-running camera at the physical edge: it delivers frames whose exposure began at the times in
    `starts` (time.monotonic()), oldest first, as a driver that reads its hardware time stamps would."""

    sensor_shape, bit_depth = (8, 8), 12

    def __init__(self, starts: list[float]) -> None:
        super().__init__()
        self.starts = list(starts)

    def _open_device(self) -> None: ...
    def _do_close(self) -> None: ...
    def _configure(self, settings) -> None: ...

    def _acquire(self, timeout_s: float) -> RawFrame:
        started = self.starts.pop(0) if self.starts else time.monotonic()
        return RawFrame(np.zeros((8, 8), np.uint16), exposure_s=0.0011, device_timestamp=123.5,
                        device_frame_number=41, exposure_started=started)  # fmt: skip


def test_frames_exposed_before_the_mirror_settled_are_discarded():
    driver = SimMirror(SimulatedBench())
    driver.settle_s = 0.05
    with SafeMirror(driver, SafetyLimits(step_interval_s=0)) as mirror:
        mirror.apply(np.full(mirror.n_electrodes, 10.0))
        before = time.monotonic()
        stale = [before - 0.2, before - 0.1, mirror.settled_at - 0.001]  # exposed during the move
        with BufferedCamera(stale) as cam:
            frame, discarded = grab_settled(cam, mirror)
            assert discarded == 3 and frame.exposure_started >= mirror.settled_at
            assert time.monotonic() >= mirror.settled_at  # it waited for the settling time too
            assert (frame.exposure_s, frame.device_timestamp, frame.device_frame_number) == (0.0011, 123.5, 41)
        with BufferedCamera([before - 1.0] * (MAX_DISCARDS + 1)) as cam, pytest.raises(DeviceTimeout, match="settled"):
            grab_settled(cam, mirror)


def test_an_roi_camera_is_registered_and_a_wrong_shape_is_refused_without_registration():
    cfg = config()
    roi = Roi(x=40, y=56, width=160, height=160)
    cfg = cfg.model_copy(
        update={
            "sim": cfg.sim.model_copy(update={"focal": cfg.sim.focal.model_copy(update={"size": 256})}),
            "focal_camera": cfg.focal_camera.model_copy(
                update={"settings": cfg.focal_camera.settings.model_copy(update={"roi": roi})}
            ),
        }
    )
    with open_devices(cfg) as dev:
        assert dev.focal_camera.frame_shape == (160, 160)
        assert model_shape(dev.focal_camera, cfg.calibration) == (128, 128)
        with pytest.raises(InputError, match="160 x 160"):
            model_shape(dev.focal_camera, cfg.calibration.model_copy(update={"register_focal": False}))


@pytest.mark.slow
def test_a_mirrored_and_turned_focal_camera_is_registered_through_the_loop(tmp_path):
    cfg = config()
    focal = cfg.sim.focal.model_copy(update={"flip_x": True, "rotation_deg": 90.0})
    cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"focal": focal})})
    settings = cfg.calibration.model_copy(update={"run_root": str(tmp_path)})
    with open_devices(cfg) as dev:
        loop = build_loop(dev, cfg)
        loop.measure_interaction_matrix()
        loop.converge()
        before = loop.reference.copy()
        cal = Calibration(loop, dev.focal_camera, lambda data: None, settings, tmp_path / "run", truth=dev.truth)
        acq = cal.acquire(before)
        reg = cal.registration
        assert reg.flipped and abs(reg.rotation_deg - 90) < 1.5 and abs(reg.pixel_scale / 0.25 - 1) < 0.02
        assert cal.acquisition.canonical.exact and acq.frames.shape[-2:] == (128, 128)
        assert acq.camera_frames.shape == acq.frames.shape  # both kept, the camera's as it took them
        assert np.array_equal(loop.reference, before)  # the probes are gone again
        assert (tmp_path / "run" / "registration.json").exists() and (tmp_path / "registration.json").exists()
        # the next run, on a camera that has since been turned back, says so
        dev.bench.settings = dev.bench.settings.model_copy(
            update={"focal": dev.bench.settings.focal.model_copy(update={"flip_x": False, "rotation_deg": 0.0})}
        )
        dev.bench._build_focal()
        again = Calibration(loop, dev.focal_camera, lambda data: None, settings, tmp_path / "run2", truth=dev.truth)
        again.register(before)
        assert any("no longer mirrored" in w for w in again.warnings)


def test_a_default_config_finds_its_pupil_and_registers(tmp_path):
    assert Config().wfs.find_pupil and Config().calibration.register_focal
