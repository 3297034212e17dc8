"""The Strehl estimate and its uncertainty (aoctl/control/strehl.py, aoctl.core.optics.metrics): the same
number wherever the spot falls between pixels, through a turned camera's resampling, and an
uncertainty that matches the scatter of repeated noisy measurements."""

import math

import numpy as np
import pytest
import torch

from aoctl.control.calibration_result import Acquisition
from aoctl.control.frame_stack import aligned_mean
from aoctl.control.registration import CanonicalFrames, measure
from aoctl.control.strehl import SYSTEMATIC_SHARE, estimate_strehl, noise_share
from aoctl.core.estimate import StrehlEstimate, format_strehl
from aoctl.core.optics.imaging import PhaseDiversityModel
from aoctl.core.optics.metrics import interpolated_peak, strehl_from_image
from tests.focal_rig import Camera

SHAPE = (128, 128)
SCALE = 0.25  # lambda F/D per pixel
ABERRATION = np.r_[0, 0, 0, 0.03, -0.02, 0.02, 0.015, -0.02, 0.01, 0.0, 0.015]  # about 0.95 Strehl


def spot(model: PhaseDiversityModel, aberration: np.ndarray, row_px: float, col_px: float) -> np.ndarray:
    """The model's in-focus image of `aberration` moved by (row_px, col_px) from the frame's centre."""
    c = np.asarray(aberration, float).copy()
    c[1] += col_px * model.pixel_scale / 4.0
    c[2] += row_px * model.pixel_scale / 4.0
    with torch.no_grad():
        return model.intensity(torch.as_tensor(c[None]), [0.0])[0, 0].double().numpy()


@pytest.fixture(scope="module")
def model() -> PhaseDiversityModel:
    return PhaseDiversityModel(11, 128, SHAPE, SCALE, dtype=torch.float64)


def test_the_continuous_peak_is_found_between_pixels(model):
    for row, col in [(0.0, 0.0), (0.5, 0.5), (0.3, -0.2), (-0.45, 0.1)]:
        image = spot(model, np.zeros(11), row, col)
        peak, r, c = interpolated_peak(image)
        assert (r, c) == pytest.approx((SHAPE[0] // 2 + row, SHAPE[1] // 2 + col), abs=0.02)
        assert peak == pytest.approx(spot(model, np.zeros(11), 0.0, 0.0).max(), rel=1e-3)


def test_the_estimate_does_not_depend_on_where_the_spot_falls_between_pixels(model):
    # the brightest pixel of this spot alone changes by about 8 % over these offsets
    strehl4 = PhaseDiversityModel(4, 128, SHAPE, SCALE)
    estimates = [strehl_from_image(spot(model, ABERRATION, r, c), strehl4) for r, c in
                 [(0.0, 0.0), (0.5, 0.5), (0.3, -0.2), (-0.45, 0.1), (2.5, -3.5)]]  # fmt: skip
    assert max(estimates) - min(estimates) < 0.002
    perfect = [strehl_from_image(spot(model, np.zeros(11), r, c), strehl4) for r, c in [(0.0, 0.0), (0.5, 0.5)]]
    assert perfect == pytest.approx([1.0, 1.0], abs=0.002)


def test_a_turned_camera_resampled_into_the_models_frame_keeps_the_strehl(model):
    """Frames interpolated by the registration's map (a camera turned 20 degrees) give the aligned camera's
    estimate to within RESAMPLED_SHARE; OpenCV's cubic kernel sharpened it by 2-3 %."""
    aberration = np.r_[ABERRATION, np.zeros(4)]  # the rig's camera renders 15 modes
    aligned, turned = Camera(aberration=aberration), Camera(turn_deg=20.0, aberration=aberration)
    canonical = CanonicalFrames(measure(turned.image, SHAPE, 0.0), SHAPE, SCALE)
    assert not canonical.exact
    strehl4 = PhaseDiversityModel(4, 128, SHAPE, SCALE)
    want = strehl_from_image(aligned.render(np.zeros(3)), strehl4, background=aligned.background)
    got = strehl_from_image(canonical(turned.render(np.zeros(3))), strehl4, background=turned.background)
    assert got == pytest.approx(want, rel=0.005)


def acquisitions(model, count: int, frames: int, photons: float, seed: int) -> list[Acquisition]:
    """In-focus planes of `frames` Poisson-noisy short frames, each at its own pointing (the beam's wander,
    0.2 lambda F/D RMS), background 0, no long exposure."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        shots = []
        for _ in range(frames):
            r, c = rng.normal(0.0, 0.2 / SCALE, 2)
            image = spot(model, ABERRATION, r, c)
            shots.append(rng.poisson(image / image.sum() * photons).astype(np.uint16))
        stack = np.stack(shots)[None]
        out.append(Acquisition(
            frames=stack, averaged=aligned_mean(stack[0].astype(float))[0][None], wander_px=np.zeros((1, frames, 2)),
            backgrounds=np.zeros(1), exposures_s=np.full(1, 1e-3),
        ))  # fmt: skip
    return out


@pytest.mark.slow  # 24 noisy sets of 6 frames: seconds
def test_the_uncertainty_matches_the_scatter_of_repeated_measurements(model):
    strehl4 = PhaseDiversityModel(4, 128, SHAPE, SCALE)
    sets = acquisitions(model, 24, 6, 2e5, seed=3)
    estimates = [estimate_strehl(a, 0, 65535.0, strehl4) for a in sets]
    values = np.array([e.value for e in estimates])
    noise = values * np.array([noise_share(a, 0, 65535.0) for a in sets])  # the frames' part of the uncertainty
    spread = float(values.std(ddof=1))
    assert 0.7 < float(np.sqrt(np.mean(noise**2))) / spread < 1.4
    floor = values * SYSTEMATIC_SHARE  # and the estimator's own systematic part beside it
    assert [e.uncertainty for e in estimates] == pytest.approx(np.hypot(noise, floor).tolist())
    truth = strehl_from_image(spot(model, ABERRATION, 0.0, 0.0), strehl4)
    assert abs(values.mean() - truth) < 3 * spread / math.sqrt(len(values)) + 0.002


def test_one_frame_per_plane_has_no_uncertainty_and_says_so(model):
    strehl4 = PhaseDiversityModel(4, 128, SHAPE, SCALE)
    one = acquisitions(model, 1, 1, 2e5, seed=4)[0]
    assert noise_share(one, 0, 65535.0) is None
    estimate = estimate_strehl(one, 0, 65535.0, strehl4)
    assert estimate.uncertainty is None and "uncertainty unknown" in str(estimate)


@pytest.mark.slow  # 300 registrations: seconds
def test_the_registrations_scale_uncertainty_matches_its_scatter():
    """Probes with noisy spot positions: the reported standard error of the pixel scale against the scatter
    of the scale over many registrations."""
    rng = np.random.default_rng(5)
    noise_px = 0.1
    scales, reported = [], []
    for _ in range(300):

        def image_at(delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            where = np.array([64.0, 64.0]) + 4.0 * delta[[2, 1]] / SCALE + rng.normal(0.0, noise_px, 2)
            rows, cols = np.mgrid[0:128, 0:128]
            image = np.exp(-((rows - where[0]) ** 2 + (cols - where[1]) ** 2) / 8.0)
            return 1000 * image, np.asarray(delta[1:3], float)

        reg = measure(image_at, SHAPE, 0.0)
        scales.append(reg.pixel_scale)
        reported.append(reg.scale_uncertainty)
    spread = np.std(scales, ddof=1) / np.mean(scales)
    assert 0.7 < float(np.sqrt(np.mean(np.square(reported)))) / spread < 1.4


def test_the_estimate_is_shown_with_its_uncertainty():
    assert str(StrehlEstimate(value=0.9874, uncertainty=0.0042)) == "0.987 +- 0.004"
    assert format_strehl(1.0031, 0.0042) == "1.003 +- 0.004"
    assert format_strehl(0.99812, 0.00031) == "0.9981 +- 0.0003"
    assert format_strehl(None, None) == "n/a"
    with pytest.raises(ValueError):
        StrehlEstimate(value=float("nan"), uncertainty=0.1)
