"""The Misell (multi-plane Gerchberg-Saxton) start and the escalation stages of the hybrid method."""

import numpy as np
import pytest
import torch

from aoctl.core.optics.metrics import residual_rms, wavefront_rms
from aoctl.core.optics.propagation import Propagator
from aoctl.core.optics.pupil import Pupil, PupilSpec
from calibration.hybrid import HybridOptions, HybridReconstructor
from calibration.lbfgs import LbfgsReconstructor
from calibration.misell import MisellOptions, MisellStart, PhaseDifferenceFit
from calibration.protocol import sample_coefficients
from calibration.reconstruct import method_stages
from calibration.settings import ReconstructionOptions

from .conftest import make_amplitudes

DIV = (-0.5, 0.0, 0.5)


def _scaled(n_modes: int, count: int, rms: float, seed: int) -> np.ndarray:
    a = sample_coefficients(n_modes, count, np.random.default_rng(seed), scale=1.0)
    return a * rms / np.sqrt((a[:, 3:] ** 2).sum(axis=1, keepdims=True))


def test_the_adjoint_propagation_is_the_adjoint_of_the_mft():
    prop = Propagator(32, (48, 40), 0.3, "mft", torch.float64)
    g = torch.Generator().manual_seed(0)
    u = torch.complex(
        torch.randn(32, 32, generator=g, dtype=torch.float64), torch.randn(32, 32, generator=g, dtype=torch.float64)
    )
    e = torch.complex(
        torch.randn(48, 40, generator=g, dtype=torch.float64), torch.randn(48, 40, generator=g, dtype=torch.float64)
    )
    lhs = torch.vdot(prop(u).flatten(), e.flatten())
    rhs = torch.vdot(u.flatten(), prop.adjoint(e).flatten())
    assert torch.allclose(lhs, rhs, rtol=1e-10)


def test_a_wrapped_phase_of_several_waves_gives_back_its_coefficients():
    pupil = Pupil(PupilSpec(n_pixels=128))
    truth = _scaled(28, 3, 1.0, seed=5)  # PV of several waves: the phase wraps many times
    w = np.tensordot(truth, pupil.basis(28), axes=(-1, 0))
    assert min(np.ptp(wi[pupil.mask]) for wi in w) > 3.0
    field = torch.as_tensor(pupil.amplitude * np.exp(2j * np.pi * w))
    fitted = PhaseDifferenceFit(pupil, 28)(field)
    np.testing.assert_allclose(fitted, truth, atol=1e-8)


def test_differences_that_wrap_at_the_rim_are_fitted_in_rounds():
    """50-mode protocol aberrations on 128 samples: steep high orders change by more than
    half a wave between neighbours near the rim, so one fit is off for half of them; rounds
    on the field with the last fit taken off give nearly all of them back exactly."""
    pupil = Pupil(PupilSpec(n_pixels=128))
    truth = sample_coefficients(50, 16, np.random.default_rng(2027))
    field = torch.as_tensor(pupil.amplitude * np.exp(2j * np.pi * np.tensordot(truth, pupil.basis(50), axes=(-1, 0))))
    once = residual_rms(PhaseDifferenceFit(pupil, 50)(field), truth)
    rounds = residual_rms(PhaseDifferenceFit(pupil, 50, rounds=8)(field), truth)
    assert (once > 1e-3).sum() >= 6, once
    assert (rounds > 1e-3).sum() <= 1 and np.median(rounds) < 1e-9, rounds
    with pytest.raises(ValueError, match="at least one round"):
        PhaseDifferenceFit(pupil, 50, rounds=0)


def test_misell_starts_far_closer_to_a_strong_aberration_than_zero():
    truth = _scaled(25, 2, 0.5, seed=21)
    amps = make_amplitudes(truth, pupil_pixels=256)
    start = MisellStart(25, (128, 128), 0.25)(amps, DIV)
    assert np.all(start[:, :3] == 0.0)
    residual = np.array([residual_rms(s, t) for s, t in zip(start, truth, strict=True)])
    assert np.all(residual < 0.5 * wavefront_rms(truth)), residual


def test_keeping_the_light_outside_the_frame_keeps_misell_near_the_truth():
    """A 0.6-wave aberration seen on a 16 lambda/D frame puts 14-20 % of its light outside it.
    Started at the truth, the projection that drops that light walks away from it; the one
    that keeps part of the model's field outside stays several times closer."""
    truth = _scaled(25, 2, 0.6, seed=31)
    frames = make_amplitudes(truth, pupil_pixels=256)[..., 32:96, 32:96]

    def drift(kept: float) -> np.ndarray:
        options = MisellOptions(iterations=10, outside_kept=kept)
        c = MisellStart(25, (64, 64), 0.25, options)(frames, DIV, start=truth)
        return np.array([residual_rms(ci, t) for ci, t in zip(c, truth, strict=True)])

    dropped, kept = drift(0.0), drift(0.6)
    assert np.all(dropped > 0.2), dropped
    assert np.all(kept < 0.5 * dropped), (kept, dropped)
    with pytest.raises(ValueError, match="share"):
        MisellOptions(outside_kept=1.5)


def test_misell_refuses_planes_and_diversity_that_do_not_match():
    m = MisellStart(10, (32, 32), 0.25)
    with pytest.raises(ValueError, match="diversity"):
        m(np.ones((1, 3, 32, 32)), (-0.5, 0.5))
    with pytest.raises(ValueError, match="S, K, H, W"):
        m(np.ones((3, 32, 32)), DIV)


def test_stages_are_named_in_the_order_they_run():
    assert HybridOptions().stages(network=True) == ["network", "lbfgs", "repoint", "misell", "fallback"]
    assert HybridOptions(misell_iterations=0, fallback_starts=0).stages(network=False) == ["lbfgs", "repoint"]
    assert HybridOptions(repoint=False, misell_iterations=0, fallback_starts=0).stages(network=False) == ["lbfgs"]
    assert HybridOptions().stages(network=True, frames=False) == ["network", "lbfgs", "misell", "fallback"]


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_the_stages_search_on_a_coarse_model_and_end_on_the_full_one():
    """At 30 modes (256-px model) the stages' starts run on 128 px; what they return is
    the full model's optimum, so its objective is the full model's at its coefficients."""
    truth = _scaled(30, 2, 0.4, seed=7)
    amps = make_amplitudes(truth)
    lbfgs = LbfgsReconstructor(30)
    # accept_ncc above 1: every stage runs
    options = HybridOptions(accept_ncc=1.1, misell_iterations=10, misell_starts=1, fallback_starts=1)
    hybrid = HybridReconstructor(None, lbfgs, 0.25, options)
    assert (lbfgs.pupil_pixels, hybrid.search.pupil_pixels) == (256, 128)
    results = hybrid.reconstruct_batch(amps, DIV)
    full = lbfgs.objective(amps, DIV)(torch.as_tensor(np.stack([r.coefficients for r in results]), dtype=torch.float32))
    for r, f in zip(results, full.tolist(), strict=True):
        assert len(r.all_objectives) == 3  # the first L-BFGS, Misell's start, the fallback start
        assert r.objective == pytest.approx(f, abs=1e-5)
    same = HybridReconstructor(None, lbfgs, 0.25, HybridOptions(search_pupil_pixels=None))
    assert same.search is lbfgs


@pytest.mark.slow
def test_without_a_network_the_stages_recover_what_zero_init_misses():
    """Strong 25-mode aberrations where L-BFGS from zero ends in a wrong minimum for some.

    The planes' pointing is held shared: with each plane's own tilt free, the NCC's zero start
    itself recovers all six (0.0017 waves at worst), which leaves the stages nothing to show."""
    truth = _scaled(25, 6, 0.55, seed=3)
    amps = make_amplitudes(truth)
    lbfgs = LbfgsReconstructor(25, shared_shift=True)
    zero = [residual_rms(r.coefficients, t) for r, t in zip(lbfgs.reconstruct_batch(amps, DIV), truth, strict=True)]
    staged = HybridReconstructor(None, lbfgs, 0.25).reconstruct_batch(amps, DIV)
    found = [residual_rms(r.coefficients, t) for r, t in zip(staged, truth, strict=True)]
    assert max(zero) > 0.1  # the set is hard for gradient descent alone
    assert sum(f < 1e-2 for f in found) > sum(z < 1e-2 for z in zero)
    assert all(f <= z + 1e-3 for f, z in zip(found, zero, strict=True))  # a stage never makes a sample worse


@pytest.mark.slow
@pytest.mark.parametrize("modes", [50, 100])
def test_a_03_wave_aberration_is_recovered_from_noiseless_intensities_at_high_mode_counts(modes):
    """`aoctl reconstruct`'s path on intensity frames: the shipped network where there is one, else misell."""
    from calibration.dataset import PhaseDiversitySet
    from calibration.network import shipped_model
    from calibration.reconstruct import reconstruct_set
    from calibration.settings import ReconstructionOptions

    truth = _scaled(modes, 2, 0.3, seed=modes)
    images = make_amplitudes(truth, pupil_pixels=512) ** 2
    data = PhaseDiversitySet(images=images, diversity=np.array(DIV), pixel_scale=0.25, coefficients=truth)
    method = "hybrid" if shipped_model(modes) else "misell"
    report = reconstruct_set(data, ReconstructionOptions(modes=modes, method=method))
    assert report.stages[-2:] == ["misell", "fallback"]
    for r in report.results:
        assert r.residual_rms < 1e-2, (method, r.residual_rms)


def test_the_report_names_repoint_only_where_frames_are_fitted():
    options = ReconstructionOptions(method="misell")
    assert method_stages(options, "frames") == ["lbfgs", "repoint", "misell", "fallback"]
    assert method_stages(options, "ncc") == ["lbfgs", "misell", "fallback"]
