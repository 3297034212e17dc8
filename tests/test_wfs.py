"""Shack-Hartmann processing on simulated frames: geometry, centroids, modal and zonal reconstruction."""

import numpy as np
import pytest

from aoctl.control.wfs import ModalReconstructor, ShackHartmann, WfsGeometry, ZonalReconstructor, find_subapertures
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
    sub = find_subapertures(cam.grab().pixels, geometry)
    yield bench, geometry, cam, sub
    cam.close()


def test_subapertures_found_from_a_reference_frame(setup):
    bench, _, _, sub = setup
    true = bench.wfs.spot_positions_um() / bench.settings.wfs.pixel_um
    dist = np.abs(sub.reference_px[:, None, :] - true[None]).sum(axis=-1).min(axis=1)
    assert sub.count > 1000 and np.median(dist) < 0.05 and dist.max() < 0.2
    assert np.hypot(*sub.pupil_yx.T).max() < 1.0


def test_modal_and_zonal_reconstruction_recover_a_known_wavefront(setup):
    bench, geometry, cam, sub = setup
    truth = np.zeros(15)
    truth[[3, 6, 10]] = [0.3, 0.2, -0.1]
    bench.common_static = truth
    try:
        m = ShackHartmann(sub, geometry, saturation=4095).measure(cam.grab().pixels)
    finally:
        bench.common_static = np.zeros(15)
    assert m.valid.all()
    est = ModalReconstructor(sub, geometry, 15).coefficients(m)
    assert np.abs(est[3:] - truth[3:]).max() < 0.01
    w = ZonalReconstructor(sub, geometry).wavefront(m)
    y, x = sub.pupil_yx.T
    from aoctl.optics.zernike import zernike_basis

    expected = np.tensordot(truth, zernike_basis(15, x, y), 1)
    expected -= expected.mean()
    assert np.sqrt(np.mean((w - expected) ** 2)) < 0.05 * np.sqrt(np.mean(expected**2))


def test_missing_and_saturated_spots_are_flagged_not_fatal(setup):
    bench, geometry, cam, sub = setup
    frame = cam.grab().pixels.copy()
    r, c = np.rint(sub.reference_px[10]).astype(int)
    frame[r - 8 : r + 8, c - 8 : c + 8] = 0  # a dead spot
    r, c = np.rint(sub.reference_px[20]).astype(int)
    frame[r, c] = 4095  # a saturated one
    m = ShackHartmann(sub, geometry, saturation=4095).measure(frame)
    assert not m.valid[10] and not m.valid[20] and m.valid.sum() == sub.count - 2
    assert np.all(m.slopes_px[[10, 20]] == 0) and np.all(np.isfinite(m.slopes_px))
    assert np.all(np.isfinite(ModalReconstructor(sub, geometry, 10).coefficients(m)))
