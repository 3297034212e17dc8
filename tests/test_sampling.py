"""The model pupil sampling an answer needs (calibration.sampling)."""

import numpy as np
import pytest

from aoctl.core.optics.pupil import Pupil, PupilSpec
from calibration.sampling import SLOPE_LINE_WAVES, needed_sampling, phase_slope


def tilt(waves: float, n_modes: int = 4) -> np.ndarray:
    a = np.zeros(n_modes)
    a[1] = waves  # Noll Z_2 = 2 x: a slope of 2 a waves per pupil radius
    return a


def slope(coefficients: np.ndarray, pupil: Pupil) -> float:
    return float(phase_slope(pupil.wavefront(coefficients), pupil))


def needed(coefficients: np.ndarray, pupil: Pupil, **line) -> int:
    return needed_sampling(slope(coefficients, pupil), pupil.n_pixels, **line)


@pytest.mark.parametrize("n_pixels", [64, 128])
def test_a_tilts_slope_is_its_gradient_per_sample(n_pixels):
    """Z_2 = 2 rho cos(theta): 2 a waves per radius, N / 2 samples per radius."""
    pupil = Pupil(PupilSpec(n_pixels=n_pixels))
    assert slope(tilt(3.0), pupil) == pytest.approx(4 * 3.0 / n_pixels, rel=1e-6)


def test_the_slope_halves_when_the_sampling_doubles():
    a = np.zeros(4)
    a[3] = 5.0  # defocus: a slope of 4 sqrt(3) rho a waves per radius, steepest at the rim
    coarse, fine = (slope(a, Pupil(PupilSpec(n_pixels=n))) for n in (64, 128))
    assert fine == pytest.approx(coarse / 2, rel=0.05)


def test_a_gentle_answer_keeps_the_models_sampling():
    pupil = Pupil(PupilSpec(n_pixels=64))
    assert slope(tilt(1.0), pupil) < SLOPE_LINE_WAVES
    assert needed(tilt(1.0), pupil) == 64


def test_a_steep_answer_gets_the_next_multiple_of_64_that_resolves_it_at_most_twice_as_fine():
    pupil = Pupil(PupilSpec(n_pixels=64))
    assert needed(tilt(8.0), pupil) == 128  # 0.5 waves per sample: 80 samples wanted
    assert needed(tilt(8.0), pupil, line_waves=0.25) == 128  # 128 exactly
    assert needed(tilt(8.0), pupil, line_waves=0.2) == 128  # 160 wanted, at most 2 N
    assert needed(tilt(8.0), pupil, line_waves=0.2, most=192) == 192


def test_the_slopes_of_a_batch_are_each_maps_own():
    pupil = Pupil(PupilSpec(n_pixels=64))
    maps = pupil.wavefront(np.stack([tilt(1.0), tilt(3.0)]))
    assert phase_slope(maps, pupil) == pytest.approx([4 / 64, 12 / 64], rel=1e-6)
