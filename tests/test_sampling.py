"""The model pupil sampling an answer needs (calibration.sampling)."""

import numpy as np
import pytest

from aoctl.core.optics.pupil import Pupil, PupilSpec
from calibration.sampling import SLOPE_LINE_WAVES, needed_sampling, phase_slope


def tilt(waves: float, n_modes: int = 4) -> np.ndarray:
    a = np.zeros(n_modes)
    a[1] = waves  # Noll Z_2 = 2 x: a slope of 2 a waves per pupil radius
    return a


@pytest.mark.parametrize("n_pixels", [64, 128])
def test_a_tilts_slope_is_its_gradient_per_sample(n_pixels):
    """Z_2 = 2 rho cos(theta): 2 a waves per radius, N / 2 samples per radius."""
    pupil = Pupil(PupilSpec(n_pixels=n_pixels))
    assert phase_slope(tilt(3.0), pupil) == pytest.approx(4 * 3.0 / n_pixels, rel=1e-6)


def test_the_slope_halves_when_the_sampling_doubles():
    a = np.zeros(4)
    a[3] = 5.0  # defocus: a slope of 4 sqrt(3) rho a waves per radius, steepest at the rim
    coarse, fine = (phase_slope(a, Pupil(PupilSpec(n_pixels=n))) for n in (64, 128))
    assert fine == pytest.approx(coarse / 2, rel=0.05)


def test_a_gentle_answer_keeps_the_models_sampling():
    pupil = Pupil(PupilSpec(n_pixels=64))
    assert phase_slope(tilt(1.0), pupil) < SLOPE_LINE_WAVES
    assert needed_sampling(tilt(1.0), pupil) == 64


def test_a_steep_answer_gets_the_next_multiple_of_64_that_resolves_it_at_most_twice_as_fine():
    pupil = Pupil(PupilSpec(n_pixels=64))
    assert needed_sampling(tilt(8.0), pupil) == 128  # 0.5 waves per sample: 80 samples wanted
    assert needed_sampling(tilt(8.0), pupil, line_waves=0.25) == 128  # 128 exactly
    assert needed_sampling(tilt(8.0), pupil, line_waves=0.2) == 128  # 160 wanted, at most 2 N
    assert needed_sampling(tilt(8.0), pupil, line_waves=0.2, most=192) == 192
