"""Residual RMS, efficiency and Strehl ratio."""

import numpy as np
import pytest
import torch

from aoctl.core.optics import metrics
from aoctl.core.optics.imaging import PhaseDiversityModel
from aoctl.core.optics.pupil import Pupil, PupilSpec


def test_residual_rms_ignores_piston_and_tilt_and_matches_the_map():
    p = Pupil(PupilSpec(n_pixels=256))
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=15) * 0.1, rng.normal(size=10) * 0.1
    r = metrics.residual_rms(a, b)
    diff = np.concatenate([b, np.zeros(5)]) - a
    assert np.isclose(r, np.sqrt(np.sum(diff[3:] ** 2)))
    shifted = a.copy()
    shifted[:3] += [1.0, -2.0, 3.0]
    assert np.isclose(metrics.residual_rms(shifted, b), r)
    assert np.isclose(metrics.map_rms(p.wavefront(a - np.pad(b, (0, 5))), p), r, rtol=2e-2)


def test_efficiency():
    t = np.array([0, 0, 0, 0.3, 0.4])
    assert np.isclose(metrics.efficiency(t, t), 1.0)
    assert np.isclose(metrics.efficiency(np.zeros(5), t), 0.0)
    assert np.isclose(metrics.efficiency(t * 0.9, t), 0.9)
    assert np.isnan(metrics.efficiency(t, np.zeros(5)))


def test_strehl_of_a_small_aberration_follows_marechal():
    p = Pupil(PupilSpec(n_pixels=256))
    rng = np.random.default_rng(4)
    for sigma in (0.02, 0.05):
        c = np.zeros(21)
        c[3:] = rng.normal(size=18)
        c *= sigma / metrics.wavefront_rms(c)
        u = p.amplitude * np.exp(2j * np.pi * p.wavefront(c))
        s = metrics.strehl_from_field(u, p.amplitude)
        assert s == pytest.approx(np.exp(-((2 * np.pi * sigma) ** 2)), rel=0.01)


def test_strehl_from_image_is_one_for_a_perfect_spot_off_pixel_centre():
    m = PhaseDiversityModel(4, 128, (64, 64), 0.5, dtype=torch.float64)
    a = torch.tensor([[0.0, 0.3 * 0.5 / 4, -0.45 * 0.5 / 4, 0.0]])  # (0.3, -0.45) px off centre
    img = m.intensity(a, [0.0])[0, 0].numpy()
    assert metrics.strehl_from_image(img, m) == pytest.approx(1.0, abs=0.01)
    assert metrics.strehl_from_image(img * 7.5, m) == pytest.approx(1.0, abs=0.01)


@pytest.mark.slow  # seconds of work: the README's command stays under 3 min
def test_strehl_from_image_agrees_with_the_field():
    m = PhaseDiversityModel(11, 128, (128, 128), 0.5, dtype=torch.float64)
    rng = np.random.default_rng(8)
    c = np.zeros(11)
    c[3:] = rng.normal(size=8)
    c *= 0.06 / metrics.wavefront_rms(c)
    img = m.intensity(torch.tensor(c[None]), [0.0])[0, 0].numpy()
    p = m.pupil
    # the peak of an aberrated spot sits where its (Zernike) tilt puts it: the field Strehl
    # with the best tilt removed is the reference
    best = max(
        metrics.strehl_from_field(
            p.amplitude * np.exp(2j * np.pi * p.wavefront(c + np.r_[0, tx, ty, np.zeros(8)])), p.amplitude
        )
        for tx in np.linspace(-0.02, 0.02, 21)
        for ty in np.linspace(-0.02, 0.02, 21)
    )
    assert metrics.strehl_from_image(img, m) == pytest.approx(best, abs=0.02)


def test_strehl_from_image_rejects_bad_frames():
    m = PhaseDiversityModel(4, 32, (16, 16), 0.5)
    with pytest.raises(ValueError, match="no light"):
        metrics.strehl_from_image(np.zeros((16, 16)), m)
    with pytest.raises(ValueError, match="NaN"):
        metrics.strehl_from_image(np.full((16, 16), np.nan), m)
    with pytest.raises(ValueError, match="expects"):
        metrics.strehl_from_image(np.ones((8, 8)), m)
