"""The recorded-frame path: frame objective, noise measured in the frames, masks, quality, CRB."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aoctl.core.optics.camera import CameraModel
from aoctl.core.optics.imaging import PhaseDiversityModel
from aoctl.core.optics.metrics import residual_rms
from calibration.crb import crb_rms
from calibration.dataset import PhaseDiversitySet
from calibration.frame_defects import full_scale
from calibration.frame_noise import estimate_noise
from calibration.frame_objective import FrameObjective, tilt_per_pixel
from calibration.frames import CameraNoise, prepare_frames, prepare_set
from calibration.lbfgs import LbfgsReconstructor
from calibration.quality import matched, warnings

DIV = (-0.5, 0.0, 0.5)


def truth_of(n_modes: int, rms: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = np.zeros(n_modes)
    a[3:] = rng.normal(0.0, 1.0, n_modes - 3) / np.arange(4, n_modes + 1) ** 0.5
    return a * rms / np.linalg.norm(a[3:])


def intensities(coefficients: np.ndarray, size: int, pupil: int = 128, pixel_scale: float = 0.25) -> np.ndarray:
    """Noiseless |E|^2 (S, K, size, size) made on a finer pupil than the reconstruction's."""
    c = np.atleast_2d(coefficients)
    m = PhaseDiversityModel(c.shape[1], pupil, (size, size), pixel_scale, dtype=torch.float64)
    with torch.no_grad():
        return m.intensity(torch.as_tensor(c), DIV).numpy()


def expose(intensity: np.ndarray, camera: CameraModel, seed: int) -> np.ndarray:
    return np.stack([camera.expose(s, np.random.default_rng([seed, i])) for i, s in enumerate(intensity)])


def reconstruct(frames, n_modes, init="zero", shape=(64, 64), **kw):
    rec = LbfgsReconstructor(n_modes, shape=shape, pupil_pixels=64, dtype=torch.float64, **kw)
    return rec.reconstruct_batch(frames, DIV, init=init)


def test_gradient_matches_finite_differences():
    m = PhaseDiversityModel(10, 32, (32, 32), 0.25, dtype=torch.float64)
    frames = intensities(truth_of(10, 0.2, 1), 32, pupil=32)[0] * 1e4 + 3.0
    rng = np.random.default_rng(0)
    weights = rng.uniform(0.5, 2.0, frames.shape) / (frames + 1.0)
    weights[1, 10:12, 10:12] = 0.0
    obj = FrameObjective(m, frames, weights, DIV)
    a = torch.as_tensor(truth_of(10, 0.25, 2)[None] + 0.01)
    f, g = obj.value_and_grad(a)
    for j in (1, 2, 3, 6, 9):
        step = torch.zeros_like(a)
        step[0, j] = 1e-6
        numeric = (obj(a + step) - obj(a - step)) / 2e-6
        assert float(numeric) == pytest.approx(float(g[0, j]), rel=1e-4, abs=1e-9)
    assert 0.0 < float(f) < 1.0


def test_model_light_on_and_off_the_frame_adds_up():
    """Parseval: a frame of 64 lambda/D holds nearly all of a flat wavefront's light, a small one far less."""
    big = PhaseDiversityModel(4, 64, (256, 256), 0.25, dtype=torch.float64)
    small = PhaseDiversityModel(4, 64, (16, 16), 0.25, dtype=torch.float64)
    for m, lo, hi in ((big, 0.99, 1.0005), (small, 0.05, 0.95)):
        frames = np.ones((3, *m.shape))
        obj = FrameObjective(m, frames, np.ones_like(frames), DIV)
        inside = obj.fit(torch.zeros(1, 4, dtype=torch.float64)).inside[0]
        assert torch.all((inside > lo) & (inside < hi)), inside


def test_noise_measured_in_the_frames_matches_the_camera():
    """Photon slope and read noise from one frame each, against a camera of known gain."""
    inten = intensities(truth_of(15, 0.3, 3), 128)[0]
    gain, read = 2.0, 6.0  # electrons per ADU, electrons
    cam = CameraModel(photons=3e6, background=30.0, read_noise=read, gain=gain, bit_depth=16, peak_fraction=None)
    frames = cam.expose(inten, np.random.default_rng(1))
    for k in range(3):
        noise = estimate_noise(frames[k], np.ones(frames[k].shape, bool), 0.25, integer=True)
        assert noise.photon_slope == pytest.approx(1.0 / gain, rel=0.2)
        expected_read = (read**2 + 30.0) / gain**2 + 1.0 / 12.0  # read noise, background photons, rounding
        assert noise.read_variance == pytest.approx(expected_read, rel=0.3)


def test_spot_position_is_fitted_to_a_fraction_of_a_pixel():
    truth = truth_of(10, 0.15, 4)
    truth[1], truth[2] = 1.7 * tilt_per_pixel(0.25), -2.3 * tilt_per_pixel(0.25)  # +1.7 px in x, -2.3 px in y
    prep = prepare_frames(intensities(truth, 64) * 1e4, 0.25)
    for shared in (True, False):
        r = reconstruct(prep.frames, 10, shared_shift=shared)[0]
        assert np.allclose(r.shift_px, [(-2.3, 1.7)] * 3, atol=0.02)  # every plane, rows and cols
        assert residual_rms(r.coefficients, truth) < 2e-3


def pointed_intensities(truths: np.ndarray, shifts_px: np.ndarray, size: int = 64) -> np.ndarray:
    """Noiseless |E|^2 (S, K, size, size), plane k of sample s moved by shifts_px[s, k] = (rows, cols)."""
    m = PhaseDiversityModel(truths.shape[1], 128, (size, size), 0.25, dtype=torch.float64)
    tilt = np.stack([shifts_px[..., 1], shifts_px[..., 0]], axis=-1) * tilt_per_pixel(0.25)  # (Z_2, Z_3) = (x, y)
    with torch.no_grad():
        return m.intensity(torch.as_tensor(truths), DIV, torch.as_tensor(tilt)).numpy()


def test_planes_with_their_own_pointing_are_reconstructed_as_well_as_co_pointed_ones():
    """Each plane moved on its own by up to 1 lambda F/D per axis: as good as the same samples co-pointed,
    and each plane's fitted position within a small fraction of a pixel of where it was put."""
    rng = np.random.default_rng(7)
    truths = np.stack([truth_of(15, 0.25, 20 + s) for s in range(4)])
    shifts = rng.uniform(-4.0, 4.0, (4, 3, 2))  # pixels of 0.25 lambda F/D: up to 1 lambda F/D
    moved = prepare_frames(pointed_intensities(truths, shifts) * 1e4, 0.25).frames
    still = prepare_frames(pointed_intensities(truths, np.zeros_like(shifts)) * 1e4, 0.25).frames
    for r_moved, r_still, truth, shift in zip(
        reconstruct(moved, 15), reconstruct(still, 15), truths, shifts, strict=True
    ):
        assert residual_rms(r_moved.coefficients, truth) < max(1.2 * residual_rms(r_still.coefficients, truth), 2e-4)
        assert np.abs(r_moved.shift_px - shift).max() < 0.02
        assert np.abs(r_still.shift_px).max() < 0.02
    shared = reconstruct(moved, 15, shared_shift=True)  # one position for all planes cannot match them
    assert min(residual_rms(r.coefficients, t) for r, t in zip(shared, truths, strict=True)) > 5e-3


def test_per_plane_pointing_with_photon_and_read_noise():
    """12-bit frames of 1e5 photons, planes moved apart by sub-pixel amounts: near the co-pointed accuracy."""
    truths = np.stack([truth_of(15, 0.2, 30 + s) for s in range(3)])
    shifts = np.random.default_rng(8).uniform(-1.5, 1.5, (3, 3, 2))
    cam = CameraModel(photons=1e5, background=20.0, read_noise=3.0, gain=1.0, bit_depth=12, peak_fraction=0.8)
    errors = {}
    for name, s in (("moved", shifts), ("still", np.zeros_like(shifts))):
        prep = prepare_frames(expose(pointed_intensities(truths, s), cam, 9), 0.25)
        rs = reconstruct(prep.frames, 15)
        errors[name] = np.median([residual_rms(r.coefficients, t) for r, t in zip(rs, truths, strict=True)])
        if name == "moved":
            assert max(np.abs(r.shift_px - sh).max() for r, sh in zip(rs, s, strict=True)) < 0.1
    assert errors["moved"] < 1.3 * errors["still"], errors


def test_a_halo_reaching_the_border_costs_no_accuracy():
    """0.45 waves in 64 x 64 frames (the defocused halo leaves the frame) against 128 x 128 frames."""
    truth = truth_of(15, 0.45, 5)
    start = truth + np.random.default_rng(2).normal(0, 0.02, 15)
    errors = {}
    for size in (64, 128):
        prep = prepare_frames(intensities(truth, size) * 1e4, 0.25)
        r = reconstruct(prep.frames, 15, init=start, shape=(size, size))[0]
        errors[size] = residual_rms(r.coefficients, truth)
        outside = max(1 - i for i in r.fit["inside"])
    assert outside > 0.05  # the small frame really does miss light
    assert errors[64] < max(1.5 * errors[128], 1e-3), errors


def noisy_frames(seed: int, bits: int = 12, photons: float = 1e6) -> tuple[np.ndarray, np.ndarray]:
    truth = truth_of(10, 0.2, seed)
    cam = CameraModel(photons=photons, background=20.0, read_noise=3.0, bit_depth=bits)
    return truth, expose(intensities(truth, 64), cam, seed).astype(np.uint16)  # (1, K, H, W)


def test_masking_a_saturated_core_costs_little():
    truth, frames = noisy_frames(6)
    clean = reconstruct(prepare_frames(frames, 0.25).frames, 10, init=truth[None])[0]
    clipped = frames.copy()
    level = int(0.5 * frames[0, 1].max())
    clipped[0, 1] = np.minimum(clipped[0, 1], level)
    prep = prepare_frames(clipped, 0.25, saturation=level)
    assert prep.masked[0, 1] >= 4 and "saturated pixels" in prep.notes[0][0]
    masked = reconstruct(prep.frames, 10, init=truth[None])[0]
    e_clean, e_masked = residual_rms(clean.coefficients, truth), residual_rms(masked.coefficients, truth)
    assert e_masked < max(2.0 * e_clean, 2e-3), (e_clean, e_masked)
    unmasked = reconstruct(prepare_frames(clipped, 0.25, saturation=65535).frames, 10, init=truth[None])[0]
    assert residual_rms(unmasked.coefficients, truth) > e_masked  # the mask is what saves it


def test_a_hot_pixel_is_found_and_masked():
    truth, frames = noisy_frames(7)
    hot = frames.copy()
    hot[0, 0, 50, 12] = 60000
    prep = prepare_frames(hot, 0.25, saturation=65535)
    assert prep.masked[0].tolist() == [1, 0, 0] and "hot pixel" in prep.notes[0][0]
    r = reconstruct(prep.frames, 10)[0]
    assert residual_rms(r.coefficients, truth) < 3e-3


def test_twelve_bit_clipping_inside_a_sixteen_bit_file_is_seen():
    _, frames = noisy_frames(8)
    frames = np.minimum(frames, 4095).astype(np.uint16)
    frames[0, 1, 30:33, 30:33] = 4095
    level, source = full_scale(frames, None)
    assert level == 4095 and "12-bit" in source
    data = PhaseDiversitySet(images=frames, diversity=DIV, pixel_scale=0.25)
    notes = prepare_set(data).notes[0]
    assert any("saturated pixels" in n and "12-bit" in n for n in notes)


def test_a_poor_match_carries_its_warning():
    truth, frames = noisy_frames(9)
    prep = prepare_frames(frames, 0.25)
    good = reconstruct(prep.frames, 10, init=truth[None])[0]
    assert not any("poor match" in line for line in warnings(good, DIV))
    wrong = truth.copy()
    wrong[3:] = -truth[3:] + 0.3  # far from the data; two iterations cannot get there
    from calibration.batched_lbfgs import LbfgsOptions

    poor = reconstruct(prep.frames, 10, init=wrong[None], settings=LbfgsOptions(max_iter=2))[0]
    lines = [line for line in warnings(poor, DIV) if "poor match" in line]
    assert len(lines) == 3


def test_a_fit_short_of_its_noise_is_not_matched_and_says_so():
    """1 % of a plane's signal unexplained is far under the 20 % of a poor match, yet it is what the search's
    wrong minima leave on clean frames (issue 35): the fit is not `matched` and the user reads why."""
    truth, frames = noisy_frames(9)
    prep = prepare_frames(frames, 0.25)
    rec = LbfgsReconstructor(10, shape=(64, 64), pupil_pixels=64, dtype=torch.float64)
    good = rec.reconstruct_starts(prep.frames, DIV, truth[None, None])[0]
    assert matched(good, 3) is True
    assert not any("local minimum" in line for line in warnings(good, DIV))
    near = good.coefficients.copy()
    near[5] += 0.02  # waves of one mode, every other parameter at the converged fit
    from calibration.batched_lbfgs import LbfgsOptions

    off = rec.reconstruct_starts(
        prep.frames, DIV, near[None, None], settings=LbfgsOptions(max_iter=0), pointing=good.pointing[None]
    )[0]
    assert matched(off, 3) is False
    lines = [line for line in warnings(off, DIV) if "possibly a local minimum" in line]
    assert lines and not any("poor match" in line for line in warnings(off, DIV))


@pytest.mark.slow  # seconds of work: the README's command stays under 3 min
def test_the_bound_agrees_with_the_scatter_of_noisy_reconstructions():
    """60 exposures of one 0.1-wave aberration: RMS error of the fit against the Cramer-Rao bound, with each
    plane's pointing fitted (the default) and with one shared pointing; the planes' own pointing is 4 more
    nuisance parameters, so its bound is higher."""
    n_modes, photons = 10, 1e5
    truth = truth_of(n_modes, 0.1, 10)
    model = PhaseDiversityModel(n_modes, 64, (64, 64), 0.25, dtype=torch.float64)
    with torch.no_grad():
        inten = model.intensity(torch.as_tensor(truth[None]), DIV)[0].numpy()
    cam = CameraModel(photons=photons, background=2.0, read_noise=2.0, gain=1.0, bit_depth=20, peak_fraction=None)
    frames = np.stack([cam.expose(inten, np.random.default_rng([r, 5])) for r in range(60)])
    prep = prepare_frames(frames, 0.25, camera=CameraNoise(1.0, 2.0))
    bounds = {}
    for shared in (False, True):
        bounds[shared] = crb_rms(
            model, truth, DIV, photons, background=2.0, read_noise=2.0, per_plane_pointing=not shared
        )
        fits = reconstruct(prep.frames, n_modes, init=np.tile(truth, (60, 1)), shared_shift=shared)
        est = np.array([r.coefficients for r in fits])
        rms = np.sqrt(np.mean(np.sum((est[:, 3:] - truth[3:]) ** 2, axis=1)))
        assert 0.8 < rms / bounds[shared] < 1.3, (shared, rms, bounds[shared])
    assert bounds[False] > bounds[True]
    # photon noise alone: the bound falls as 1 / sqrt(photons)
    poisson = crb_rms(model, truth, DIV, photons)
    assert crb_rms(model, truth, DIV, 10 * photons) == pytest.approx(poisson / np.sqrt(10), rel=1e-3)


@pytest.mark.parametrize("units", [1e-12, 1.0, 1e12])
def test_any_units_of_the_frames_give_the_same_fit(units):
    """Frames in any units (an HCIPy power, ADU, photons): float32 sums must neither overflow nor underflow."""
    truth = truth_of(10, 0.2, 11)
    inten = intensities(truth, 64)
    offset = 1e-3 * inten.max()
    prep = prepare_frames((inten + offset) * units, 0.25)
    rec = LbfgsReconstructor(10, shape=(64, 64), pupil_pixels=64)  # float32, as by default
    r = rec.reconstruct_batch(prep.frames, DIV)[0]
    assert residual_rms(r.coefficients, truth) < 2e-3
    assert r.fit["background"] == pytest.approx([offset * units] * 3, abs=1e-4 * inten.max() * units)
