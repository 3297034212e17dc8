"""The diversity measured from the planes' second moments (aoctl/control/diversity_check.py)."""

import numpy as np
import pytest
import torch

from aoctl.control.diversity_check import (
    DIVERSITY_TOLERANCE,
    DiversityCheck,
    focal_path_advice,
    measure_diversity,
    offset_free_moments,
    symmetric_planes,
    wfs_scale,
)
from aoctl.core.optics.imaging import PhaseDiversityModel


@pytest.fixture(scope="module")
def model():
    return PhaseDiversityModel(25, 64, (96, 96), 0.25)


def planes(model, coefficients, diversity, photons=2e6, seed=0) -> np.ndarray:
    """Camera-like planes: photon noise on the model's images, each with `photons` in the frame."""
    with torch.no_grad():
        img = model.intensity(coefficients[None], diversity)[0].double().numpy()
    img = img / img.sum(axis=(-2, -1), keepdims=True) * photons
    return np.random.default_rng(seed).poisson(img).astype(float)


@pytest.mark.parametrize("scale", [0.9, 1.0, 1.1])
def test_the_real_diversity_is_measured(model, scale):
    rng = np.random.default_rng(1)
    c = np.zeros(25)
    c[3:] = rng.normal(0, 0.05, 22)
    configured = np.array([-0.5, 0.0, 0.5])
    check = measure_diversity(planes(model, c, scale * configured), configured, c, model)
    assert abs(check.scale - scale) < 0.02
    assert check.within_tolerance == (abs(scale - 1) <= DIVERSITY_TOLERANCE)
    assert ("off" in check.summary()) != check.within_tolerance


def test_the_estimate_need_not_be_exact(model):
    """The aberration's own terms cancel in the symmetric second difference of plain moments; within the
    moments' window and with the border's mean taken off the flux they nearly do: a zero estimate measures
    the same diversity as the true one within 4 % (plain moments: 1.4 %, but a camera's background moved those
    by -30 to +15 %, below)."""
    c = np.zeros(25)
    c[[4, 6, 10]] = [0.08, -0.06, 0.05]
    configured = np.array([-0.5, 0.0, 0.5])
    frames = planes(model, c, configured)
    exact = measure_diversity(frames, configured, c, model).scale
    assert abs(measure_diversity(frames, configured, np.zeros(25), model).scale - exact) < 0.04


def camera_planes(model, coefficients, diversity, seed=0, peak_adu=3000.0, background_e=20.0, read_noise_e=3.0):
    """One 12-bit frame per plane: photon noise, a background, read noise, whole ADU, the focused plane's peak at
    `peak_adu`; then the background taken off as the calibration takes it (the border's median)."""
    from calibration.preprocess import background_level

    with torch.no_grad():
        img = model.intensity(coefficients[None], diversity)[0].double().numpy()
    rng = np.random.default_rng(seed)
    e = img / img[list(diversity).index(0.0)].max() * peak_adu
    raw = np.clip(np.floor(rng.poisson(e + background_e) + rng.normal(0, read_noise_e, e.shape) + 0.5), 0, 4095)
    return np.stack([p - background_level(p, 4) for p in raw])


@pytest.mark.parametrize("scale", [0.9, 1.0, 1.1])
def test_a_cameras_background_and_read_noise_leave_the_measurement_within_its_tolerance(model, scale):
    """Single 12-bit frames: the border's median rounds the background by up to half an ADU, which every pixel
    carries; weighed by r^2 over the whole frame that moved the plain moments' diversity by -30 to +15 % on
    HCIPy's frames (docs/decisions.md).  The offset-free moments stay within the check's tolerance."""
    configured = np.array([-0.5, 0.0, 0.5])
    for seed in range(4):
        c = np.zeros(25)
        c[3:] = np.random.default_rng(10 + seed).normal(0, 0.04, 22)
        check = measure_diversity(camera_planes(model, c, scale * configured, seed), configured, c, model)
        assert abs(check.scale / scale - 1) < DIVERSITY_TOLERANCE * 0.6, (seed, check.scale)


def test_moments_and_planes():
    img = np.zeros((1, 33, 33))
    img[0, 16, [12, 20]] = 1.0  # two points 4 px either side of the centroid
    wide = offset_free_moments(img, 1e6)[0]  # a window wider than the frame: the plain moment less its mean r^2
    yy, xx = np.mgrid[0:33, 0:33]
    assert wide == pytest.approx(16.0 - np.mean((yy - 16) ** 2 + (xx - 16) ** 2))
    # a constant adds nothing to the numerator, and the border's mean takes it off the flux
    assert offset_free_moments(img + 5.0, 8.0)[0] == pytest.approx(offset_free_moments(img, 8.0)[0])
    assert symmetric_planes([-0.5, 0.0, 0.5]) == (0, 1, 2)
    assert symmetric_planes([0.0, 0.5, -0.5]) == (2, 0, 1)
    assert symmetric_planes([-0.5, 0.5]) is None  # no focused plane: nothing to measure against
    with pytest.raises(ValueError, match="no light"):
        offset_free_moments(np.zeros((1, 16, 16)), 4.0)


def fft_planes(astig_waves: float, diversity: np.ndarray, photons: float = 2e6, seed: int = 0) -> np.ndarray:
    """Planes made without the project's optics: a numpy FFT of a 64-pixel pupil padded to 256 (0.25
    lambda F/D per pixel), with Noll Z_6 astigmatism and the planes' Z_4, cropped to 96 x 96, photon noise."""
    n, size, crop = 64, 256, 96
    y, x = (np.mgrid[:n, :n] - (n - 1) / 2) / (n / 2)
    r2 = x**2 + y**2
    pupil = r2 <= 1
    z4, z6 = np.sqrt(3) * (2 * r2 - 1), np.sqrt(6) * (x**2 - y**2)
    rng = np.random.default_rng(seed)
    out = []
    for alpha in diversity:
        field = np.zeros((size, size), complex)
        field[:n, :n] = pupil * np.exp(2j * np.pi * (astig_waves * z6 + alpha * z4))
        image = np.abs(np.fft.fftshift(np.fft.fft2(field))) ** 2
        c = size // 2
        image = image[c - crop // 2 : c + crop // 2, c - crop // 2 : c + crop // 2]
        out.append(rng.poisson(image / image.sum() * photons).astype(float))
    return np.stack(out)


@pytest.mark.parametrize("scale", [0.9, 1.0, 1.1])
def test_the_diversity_of_planes_made_by_other_code_is_measured(model, scale):
    """The measurement against the project's model, on frames its model did not make."""
    configured = np.array([-0.5, 0.0, 0.5])
    c = np.zeros(25)
    c[5] = 0.06  # Noll 6, as the frames carry it
    check = measure_diversity(fft_planes(0.06, scale * configured), configured, c, model)
    assert abs(check.scale - scale) < 0.03, check.scale


def test_the_advice_follows_from_where_the_diversity_was_lost():
    """Planes the mirror did not make (the WFS saw them short too) are not the relay optics' fault; planes the
    WFS saw made and the focal camera sees scaled are."""
    d = np.array([-0.5, 0.0, 0.5])
    short = wfs_scale(np.array([-0.4, 0.03, 0.47]), d)
    assert short == pytest.approx(0.87)
    at_limits = DiversityCheck(scale=0.865, configured_waves=0.5, wfs_scale=short)
    assert not at_limits.within_tolerance and not at_limits.made_by_mirror and not at_limits.focal_path_off
    stop = DiversityCheck(scale=0.91, configured_waves=0.5, wfs_scale=1.002)
    assert stop.made_by_mirror and stop.focal_path_off and stop.relative == pytest.approx(0.908, abs=1e-3)
    assert "0.910 x the configured +-0.5 waves, 1.002 x at the WFS" in stop.summary()
    unknown = DiversityCheck(scale=0.91, configured_waves=0.5)
    assert unknown.made_by_mirror and unknown.focal_path_off  # no WFS figure: as before
    assert wfs_scale(None, d) is None and wfs_scale(np.zeros(2), np.array([0.0, 0.5])) is None


def test_the_advice_names_the_registration_where_its_probes_carried_coma():
    """Bench variant weak-tilt-plate, seed 313: probes with 0.7 waves of coma per wave of tilt registered
    0.215 lambda F/D per pixel on a 0.25 camera, and the diversity then read 0.877 x with no stop or relay."""
    from aoctl.control.shape_registration import COUPLED_SHARE

    check = DiversityCheck(scale=0.877, configured_waves=0.5, wfs_scale=1.0)
    assert check.focal_path_off
    coupled = focal_path_advice(check, 0.7, COUPLED_SHARE)
    assert "0.877 x" in coupled and "0.70 waves of coma" in coupled and "register_focal = false" in coupled
    assert "relay" not in coupled
    for rigid in (0.01, None):  # probes of pure tilt, or no registration: the optics
        advice = focal_path_advice(check, rigid, COUPLED_SHARE)
        assert "check the focal path's relay optics" in advice and "coma" not in advice
