"""Shack-Hartmann processing on simulated frames: geometry, centroids, modal reconstruction."""

import numpy as np
import pytest

from aoctl.control.wfs import ModalReconstructor, ShackHartmann, grid_subapertures
from drivers.wfs_geometry import WfsGeometry
from sim.bench import SimulatedBench
from sim.devices import SimShackHartmannCamera
from sim.settings import AberrationSettings, BenchSettings

FLAT = AberrationSettings(common_rms_waves=0, drift_rms_waves=0, ncpa_rms_waves=0)


@pytest.fixture(scope="module")
def setup():
    bench = SimulatedBench(BenchSettings(aberrations=FLAT))
    geometry = WfsGeometry()
    cam = SimShackHartmannCamera(bench)
    cam.open()
    sub = grid_subapertures(geometry, cam.sensor_shape)
    yield bench, geometry, cam, sub
    cam.close()


def test_the_geometry_s_subapertures_sit_on_the_simulated_spots(setup):
    bench, _, _, sub = setup
    true = bench.wfs.spot_positions_um() / bench.wfs_geometry.pixel_um
    to_grid = np.abs(true[:, None, :] - sub.reference_px[None]).sum(axis=-1).min(axis=1)
    to_spot = np.abs(sub.reference_px[:, None, :] - true[None]).sum(axis=-1).min(axis=1)
    assert to_grid.max() < 0.01  # px: every simulated spot has its subaperture
    assert np.sum(to_spot > 0.2) <= 0.01 * sub.count  # a few edge lenslets the simulator leaves dark
    half_pitch = 0.5 * np.diff(np.unique(sub.pupil_yx[:, 1]))[0] * np.sqrt(2)
    assert np.hypot(*sub.pupil_yx.T).max() < 1.0 + half_pitch  # lenslets the beam touches


def test_modal_reconstruction_recovers_a_known_wavefront(setup):
    bench, geometry, cam, sub = setup
    truth = np.zeros(15)
    truth[[3, 6, 10]] = [0.3, 0.2, -0.1]
    bench.common_static = truth
    try:
        m = ShackHartmann(sub, geometry, saturation=4095).measure(cam.grab().pixels)
    finally:
        bench.common_static = np.zeros(15)
    assert m.valid.mean() > 0.95  # all but the partly lit edge lenslets
    est = ModalReconstructor(sub, geometry, 15).coefficients(m)
    assert np.abs(est[3:] - truth[3:]).max() < 0.01


def test_missing_and_saturated_spots_are_flagged_not_fatal(setup):
    bench, geometry, cam, sub = setup
    frame = cam.grab().pixels.copy()
    sh = ShackHartmann(sub, geometry, saturation=4095)
    lit = sh.measure(frame).valid
    dead, hot = np.flatnonzero(lit)[[10, 20]]
    r, c = np.rint(sub.reference_px[dead]).astype(int)
    frame[r - 8 : r + 8, c - 8 : c + 8] = 0  # a dead spot
    r, c = np.rint(sub.reference_px[hot]).astype(int)
    frame[r, c] = 4095  # a saturated one
    m = sh.measure(frame)
    assert not m.valid[dead] and not m.valid[hot] and m.valid.sum() == lit.sum() - 2
    assert np.all(m.slopes_px[[dead, hot]] == 0) and np.all(np.isfinite(m.slopes_px))
    assert np.all(np.isfinite(ModalReconstructor(sub, geometry, 10).coefficients(m)))
