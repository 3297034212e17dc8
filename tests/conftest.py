"""Shared fixtures: small synthetic phase-diversity data made on a finer grid than the models."""

import numpy as np
import pytest

from calibration.protocol import sample_coefficients
from calibration.synthetic import SyntheticSpec, render

DIV = (-0.5, 0.0, 0.5)


def make_amplitudes(coefficients, size=128, pupil_pixels=384, diversity=DIV, pixel_scale=0.25):
    spec = SyntheticSpec(
        n_modes=coefficients.shape[-1],
        count=1,
        diversity=diversity,
        size=size,
        pupil_pixels=pupil_pixels,
        pixel_scale=pixel_scale,
    )
    return render(spec, np.atleast_2d(coefficients))


@pytest.fixture(scope="session")
def small_aberrations():
    """Three 25-mode aberrations of about 0.1 waves RMS and their amplitudes (made at 384 px)."""
    rng = np.random.default_rng(11)
    a = sample_coefficients(25, 3, rng, scale=1.0)
    a *= 0.1 / np.sqrt((a[:, 3:] ** 2).sum(axis=1, keepdims=True))
    return a, make_amplitudes(a)
