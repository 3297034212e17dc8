"""The diversity measured from the planes' second moments (aoctl/control/diversity_check.py)."""

import numpy as np
import pytest
import torch

from aoctl.control.diversity_check import DIVERSITY_TOLERANCE, measure_diversity, second_moments, symmetric_planes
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
    """The aberration's own terms cancel in the symmetric second difference: a zero estimate measures the
    same diversity as the true one, within 2 %."""
    c = np.zeros(25)
    c[[4, 6, 10]] = [0.08, -0.06, 0.05]
    configured = np.array([-0.5, 0.0, 0.5])
    frames = planes(model, c, configured)
    exact = measure_diversity(frames, configured, c, model).scale
    assert abs(measure_diversity(frames, configured, np.zeros(25), model).scale - exact) < 0.02


def test_moments_and_planes():
    img = np.zeros((1, 9, 9))
    img[0, 4, [2, 6]] = 1.0  # two points 2 px either side of the centroid
    assert second_moments(img)[0] == pytest.approx(4.0)
    assert symmetric_planes([-0.5, 0.0, 0.5]) == (0, 1, 2)
    assert symmetric_planes([0.0, 0.5, -0.5]) == (2, 0, 1)
    assert symmetric_planes([-0.5, 0.5]) is None  # no focused plane: nothing to measure against
    with pytest.raises(ValueError, match="no light"):
        second_moments(np.zeros((1, 4, 4)))
