"""The simulated bench: diffraction-limited focus, spots on the grid, pokes, NCPA, faults, seeds."""

import numpy as np
import pytest

from aoctl.core.optics.imaging import PhaseDiversityModel
from aoctl.core.optics.metrics import strehl_from_image
from drivers.errors import DeviceDisconnected, DeviceFault, DeviceTimeout
from drivers.safety import SafeMirror
from drivers.safety_limits import SafetyLimits
from sim.bench import SimulatedBench
from sim.devices import SimFocalCamera, SimMirror, SimShackHartmannCamera
from sim.settings import AberrationSettings, BenchSettings, FocalSettings, TimingSettings

FLAT = AberrationSettings(common_rms_waves=0, drift_rms_waves=0, ncpa_rms_waves=0)


def bench(**kw) -> SimulatedBench:
    return SimulatedBench(BenchSettings(**kw))


def centroids(frame: np.ndarray, b: SimulatedBench, half: int = 5) -> np.ndarray:
    """Thresholded centre of gravity (y, x) in um, in an 11 x 11 window around each reference spot."""
    px = b.wfs_geometry.pixel_um
    ref = np.floor(b.wfs.spot_positions_um() / px).astype(int)  # pixel holding each reference spot
    offs = np.arange(-half, half + 1)
    rows = ref[:, 0, None] + offs[None, :]
    cols = ref[:, 1, None] + offs[None, :]
    win = frame[rows[:, :, None], cols[:, None, :]].astype(float)
    win = np.clip(win - 0.1 * win.max(axis=(1, 2), keepdims=True), 0, None)
    total = win.sum(axis=(1, 2))
    cy = (win.sum(axis=2) * (rows + 0.5)).sum(axis=1) / total
    cx = (win.sum(axis=1) * (cols + 0.5)).sum(axis=1) / total
    return np.stack([cy, cx], axis=1) * px


def test_flat_bench_gives_a_diffraction_limited_focus_and_spots_on_the_grid():
    b = bench(aberrations=FLAT, focal=FocalSettings(jitter_lambda_d=0.0))  # the beam held still: on the axis
    assert b.true_strehl() == pytest.approx(1.0, abs=1e-9)
    with SimFocalCamera(b) as cam, SimShackHartmannCamera(b) as wfs:
        cam.configure(exposure_s=0.001)
        frame = cam.grab().pixels.astype(float)
        spots = wfs.grab().pixels
    f = b.settings.focal
    model = PhaseDiversityModel(4, f.pupil_pixels, (f.size, f.size), f.pixel_scale)
    assert strehl_from_image(frame - f.background_e / f.e_per_adu, model) == pytest.approx(1.0, abs=0.03)
    peak = np.unravel_index(np.argmax(frame), frame.shape)
    assert peak == (f.size // 2, f.size // 2)
    # the first dark ring of the Airy pattern at 1.22 lambda F/D from the axis
    row = frame[f.size // 2, f.size // 2 :]
    first_min = np.argmin(row[: int(2 / f.pixel_scale)]) * f.pixel_scale
    assert first_min == pytest.approx(1.22, abs=f.pixel_scale)
    # full lenslets' spots sit on their geometric positions
    c = centroids(spots, b)
    full = b.wfs.amplitude.all(axis=(1, 2))
    error = np.abs(c[full] - b.wfs.spot_positions_um()[full])
    assert np.median(error) < 0.02 * b.wfs_geometry.pixel_um and error.max() < 0.1 * b.wfs_geometry.pixel_um


def test_a_poke_moves_the_spots_by_the_gradient_of_its_influence_function():
    b = bench(aberrations=FLAT)
    w = b.wfs_geometry
    with SimShackHartmannCamera(b) as wfs, SimMirror(b) as dm:
        base = centroids(wfs.grab().pixels, b)
        volts = np.zeros(dm.n_electrodes)
        electrode = 20
        volts[electrode] = 100.0
        dm.write(volts)
        moved = centroids(wfs.grab().pixels, b) - base
    full = b.wfs.amplitude.all(axis=(1, 2))
    # predicted: displacement = f * d(OPD)/dX, the OPD the poke makes (waves x lambda)
    ly, lx = b.wfs.centres_um[:, 0] / (w.beam_mm * 500), b.wfs.centres_um[:, 1] / (w.beam_mm * 500)
    h = 1e-3
    wave = lambda x, y: b._wavefront_per_volt(x, y)[electrode] * 100.0  # noqa: E731
    radius_um = w.beam_mm * 500
    gx = (wave(lx + h, ly) - wave(lx - h, ly)) / (2 * h) * w.wavelength_um / radius_um
    gy = (wave(lx, ly + h) - wave(lx, ly - h)) / (2 * h) * w.wavelength_um / radius_um
    predicted = np.stack([gy, gx], axis=1) * w.focal_mm * 1000
    assert np.abs(predicted[full]).max() > 1.5 * w.pixel_um  # a visible poke
    err = moved[full] - predicted[full]
    # a fixed-window centre of gravity under-reads large shifts a little: 8 %, and shape must agree
    assert np.sqrt(np.mean(err**2)) < 0.08 * np.sqrt(np.mean(predicted[full] ** 2))
    assert np.corrcoef(moved[full].ravel(), predicted[full].ravel())[0, 1] > 0.995


def test_ncpa_changes_the_focus_but_not_the_wfs():
    # no common-path aberration: with 0.3 waves of it on a flat mirror the spot is so spread that more NCPA
    # can raise its peak
    with_ncpa = bench(aberrations=AberrationSettings(ncpa_rms_waves=0.2, common_rms_waves=0.0))
    without = bench(aberrations=AberrationSettings(ncpa_rms_waves=0.0, common_rms_waves=0.0))
    assert np.array_equal(with_ncpa.common_static, without.common_static)
    frames = []
    for b in (with_ncpa, without):
        with SimShackHartmannCamera(b) as wfs, SimFocalCamera(b) as cam:
            frames.append((wfs.grab().pixels, cam.grab().pixels))
    assert np.array_equal(frames[0][0], frames[1][0])
    assert not np.array_equal(frames[0][1], frames[1][1])
    assert with_ncpa.true_strehl() < without.true_strehl()


def test_same_seed_same_frames_other_seed_other_frames():
    def grab(seed):
        b = bench(seed=seed)
        with SimFocalCamera(b) as cam:
            return cam.grab().pixels

    assert np.array_equal(grab(3), grab(3)) and not np.array_equal(grab(3), grab(4))


def test_injected_faults_come_through_the_interfaces_as_typed_errors():
    b = bench()
    limits = SafetyLimits(step_interval_s=0)
    with SimFocalCamera(b) as cam:
        b.faults.camera_timeout("focal")
        with pytest.raises(DeviceTimeout):
            cam.grab()
        assert cam.grab().frame_number == 1  # the next frame comes
        b.faults.saturate["focal"] = 1e3
        frame = cam.grab()
        assert frame.saturated_fraction() > 0
    dm = SimMirror(b)
    with SafeMirror(dm, limits) as mirror:
        b.faults.mirror_naks_after = dm.commands + 1
        mirror.apply(np.full(dm.n_electrodes, 10.0))
        with pytest.raises(DeviceFault, match="injected"):
            mirror.apply(np.full(dm.n_electrodes, 20.0))
        b.faults.mirror_naks_after = None
        b.faults.mirror_disconnect_after = dm.commands
        with pytest.raises(DeviceDisconnected):
            mirror.apply(np.full(dm.n_electrodes, 30.0))


def test_truth_is_on_the_bench_and_the_fitting_limit_is_physical():
    b = bench()
    volts, strehl = b.fitting_limit()
    assert b.true_strehl() < strehl <= 1.0
    b.set_volts(volts)
    assert b.true_strehl() == pytest.approx(strehl, rel=1e-6)


def test_drift_moves_the_common_path_slowly_and_the_clock_is_simulated():
    b = bench(timing=TimingSettings(realtime=False, focal_fps=10))
    c0 = b.common_coefficients()
    with SimFocalCamera(b) as cam:
        for _ in range(5):
            cam.grab()
    assert b.now() == pytest.approx(0.5)
    assert 0 < np.abs(b.common_coefficients() - c0).max() < 0.01


def test_piezo_hysteresis_and_creep():
    from sim.bimorph import BimorphMirror, BimorphSettings, PiezoSettings

    m = BimorphMirror(BimorphSettings(piezo=PiezoSettings(hysteresis_v=10, creep_fraction=0.1, creep_tau_s=1.0)))
    up = m.effective_volts(np.full(m.n_electrodes, 50.0), 0.0)
    later = m.effective_volts(np.full(m.n_electrodes, 50.0), 10.0)
    assert up[0] < later[0] == pytest.approx(45.0, abs=0.01)  # creep arrives, play lags by half its band
    down = m.effective_volts(np.full(m.n_electrodes, 48.0), 20.0)
    assert down[0] == pytest.approx(45.0, abs=0.01)  # inside the play band: no motion


def test_focal_pixel_scale_is_configurable():
    b = bench(aberrations=FLAT, focal=FocalSettings(pixel_scale=0.5, size=64))
    with SimFocalCamera(b) as cam:
        cam.configure(exposure_s=0.0002)
        frame = cam.grab().pixels
    assert frame.shape == (64, 64) and np.argmax(frame) == 32 * 64 + 32


def test_the_beam_wanders_between_frames_by_its_setting():
    """Default jitter 0.2 lambda F/D RMS per axis: the spot's centroid moves from frame to frame by about that."""
    b = bench(aberrations=FLAT)
    with SimFocalCamera(b) as cam:
        cam.configure(exposure_s=0.001)
        frames = [cam.grab().pixels.astype(float) for _ in range(40)]
    f = b.settings.focal
    rows = np.arange(f.size)
    centres = np.array([[fr.sum(axis=1) @ rows, fr.sum(axis=0) @ rows] / fr.sum() for fr in frames])
    spread = centres.std(axis=0) * f.pixel_scale  # lambda F/D, per axis
    assert np.all((spread > 0.12) & (spread < 0.3)), spread


def test_real_time_mode_paces_frames_and_settling():
    import time

    b = bench(timing=TimingSettings(realtime=True, focal_fps=50, dm_settle_s=0.05))
    with SimFocalCamera(b) as cam, SimMirror(b) as dm:
        t = time.monotonic()
        for _ in range(6):
            cam.grab()
        assert time.monotonic() - t >= 5 / 50 - 1e-3
        t = time.monotonic()
        dm.write(np.zeros(dm.n_electrodes))
        assert time.monotonic() - t >= 0.05 - 1e-3
