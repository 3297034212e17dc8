"""The hybrid's repoint stage and its finer model for steep answers, on strong 100-mode inputs.

Protocol seed 2040 (a tuning set of issue 35), a clean camera, the frame objective.  The guess
is the truth itself: a perfect network.  Sample 10 (0.86 waves RMS over Noll 4-100): with each
plane's pointing started at its centroid, L-BFGS from the truth ends in another minimum, the
aberration's coma and the light the frame cuts off putting the centroids 1-3 pixels from where
the beam is.  Sample 1 (0.98 waves RMS): its phase changes by 0.44 waves per sample of a
256-sample model pupil (99th percentile), too fast for that model to render it.
"""

import numpy as np
import pytest

from aoctl.core.optics.metrics import efficiency
from calibration.dataset import PhaseDiversitySet
from calibration.hybrid import HybridOptions, HybridReconstructor
from calibration.lbfgs import LbfgsReconstructor
from calibration.protocol import sample_coefficients
from calibration.reconstruct import prepared_input
from calibration.synthetic import _streams

from .conftest import make_amplitudes

DIV = (-0.5, 0.0, 0.5)


class PerfectNetwork:
    """Stands in for a network whose guess is exactly right."""

    def __init__(self, truth: np.ndarray) -> None:
        self.truth = truth

    def coefficients(self, view, diversity, n_modes, pixel_scale):
        return np.repeat(self.truth[None, :n_modes], len(view), axis=0)


def protocol_input(sample: int):
    """Sample `sample` of protocol seed 2040 at 100 modes, made at 512 px: its truth and frames."""
    truth = sample_coefficients(100, 24, _streams(2040)[0])[sample]
    amplitudes = make_amplitudes(truth, pupil_pixels=512)
    data = PhaseDiversitySet(
        images=amplitudes.astype(np.float64) ** 2, diversity=np.array(DIV), pixel_scale=0.25, kind="intensity"
    )
    return truth, prepared_input(data, "frames")[0]


@pytest.fixture(scope="module")
def strong_input():
    return protocol_input(10)


def hybrid(truth, **options) -> HybridReconstructor:
    lbfgs = LbfgsReconstructor(100)
    return HybridReconstructor(PerfectNetwork(truth), lbfgs, 0.25, HybridOptions(**options))


@pytest.mark.slow  # a 100-mode search: tens of seconds
def test_the_centroid_start_traps_a_perfect_guess_and_repointing_frees_it(strong_input):
    truth, frames = strong_input
    first = hybrid(truth, repoint=False, misell_iterations=0, fallback_starts=0).reconstruct_batch(frames, DIV)[0]
    assert efficiency(first.coefficients, truth) < 0.95  # the trap is there
    answer = hybrid(truth, misell_iterations=0, fallback_starts=0).reconstruct_batch(frames, DIV)[0]
    assert answer.stage == "repoint"
    assert efficiency(answer.coefficients, truth) > 0.99
    assert np.all(np.abs(answer.shift_px) < 0.2)  # the beam was on the axis in every plane


@pytest.mark.slow
def test_an_answer_too_steep_for_the_model_is_refined_on_a_finer_one():
    """From the truth, the beam's pointing given: the 256-sample model's own optimum is off."""
    truth, frames = protocol_input(1)
    rec = hybrid(truth)
    on_axis = np.zeros((1, len(DIV), 2))
    coarse = rec.lbfgs.reconstruct_starts(frames, DIV, truth[None, None], pointing=on_axis)
    assert efficiency(coarse[0].coefficients, truth) < 0.99  # the 256 floor
    fine = rec.resolve(frames, DIV, coarse)[0]
    assert fine.pupil_pixels == 320  # 256 x 0.44 / 0.4, up to a multiple of 64
    assert efficiency(fine.coefficients, truth) > 0.99
