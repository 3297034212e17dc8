"""Classical reconstruction: NCC objective and L-BFGS."""

import numpy as np
import pytest
import torch

from aoctl.core.optics.imaging import PhaseDiversityModel
from aoctl.core.optics.metrics import residual_rms
from calibration.lbfgs import LbfgsReconstructor, default_pupil_pixels
from calibration.objective import NCCObjective

from .conftest import DIV, make_amplitudes


def test_objective_is_minus_k_at_the_truth_and_shift_invariant():
    m = PhaseDiversityModel(10, 64, (64, 64), 0.25, dtype=torch.float64)
    a = torch.zeros(1, 10, dtype=torch.float64)
    a[0, 3:] = torch.linspace(-0.1, 0.1, 7)
    data = m.amplitude(a, DIV)[0]
    for shared in (True, False):
        obj = NCCObjective(m, data, DIV, shared_shift=shared)
        assert obj(a).item() == pytest.approx(-3.0, abs=1e-9)
        rolled = NCCObjective(m, torch.roll(data, (3, -5), dims=(-2, -1)), DIV, shared_shift=shared)
        assert rolled(a).item() == pytest.approx(-3.0, abs=1e-9)
        assert obj(a * 0.5).item() > -3.0 + 1e-4


def test_per_plane_shift_matches_planes_the_shared_shift_cannot():
    m = PhaseDiversityModel(10, 64, (64, 64), 0.25, dtype=torch.float64)
    a = torch.zeros(1, 10, dtype=torch.float64)
    a[0, 3:] = torch.linspace(-0.1, 0.1, 7)
    data = m.amplitude(a, DIV)[0].clone()
    data[0] = torch.roll(data[0], (4, 0), dims=(-2, -1))  # one plane moved on its own
    assert NCCObjective(m, data, DIV, shared_shift=False)(a).item() == pytest.approx(-3.0, abs=1e-9)
    assert NCCObjective(m, data, DIV, shared_shift=True)(a).item() > -2.99


def test_zero_init_recovers_a_small_aberration_below_1e_3(small_aberrations):
    truth, amps = small_aberrations
    rec = LbfgsReconstructor(25)
    for a, x in zip(truth, amps, strict=True):
        r = rec.reconstruct(x, DIV)
        assert residual_rms(r.coefficients, a) < 1e-3
        assert np.all(r.coefficients[:3] == 0)  # piston and tilt are not sensed: reported 0
        assert r.objective == pytest.approx(-3.0, abs=1e-4)


def test_paper_objective_and_float64_fft_path_also_converge(small_aberrations):
    truth, amps = small_aberrations
    per_plane = LbfgsReconstructor(25, shared_shift=False)
    assert residual_rms(per_plane.reconstruct(amps[0], DIV).coefficients, truth[0]) < 1e-3
    fft64 = LbfgsReconstructor(25, method="fft", dtype=torch.float64, shared_shift=True)
    assert residual_rms(fft64.reconstruct(amps[1], DIV).coefficients, truth[1]) < 1e-3


@pytest.mark.parametrize("diversity", [(-0.5, 0.5), (-0.75, -0.25, 0.25, 0.75)])
def test_any_set_of_planes(small_aberrations, diversity):
    truth, _ = small_aberrations
    x = make_amplitudes(truth[2], diversity=diversity)[0]
    r = LbfgsReconstructor(25).reconstruct(x, diversity)
    assert residual_rms(r.coefficients, truth[2]) < 1e-3


def test_reconstruction_survives_a_shifted_frame(small_aberrations):
    truth, amps = small_aberrations
    shifted = np.roll(amps[0], (2, -3), axis=(-2, -1))
    r = LbfgsReconstructor(25).reconstruct(shifted, DIV)
    assert residual_rms(r.coefficients, truth[0]) < 2e-3


@pytest.mark.slow  # seconds of work: the README's command stays under 3 min
def test_best_of_k_random_starts_is_reproducible_and_picks_the_lowest(small_aberrations):
    _, amps = small_aberrations
    rec = LbfgsReconstructor(25, settings=None, shared_shift=True)  # the starts' bookkeeping, not the pointing
    r1 = rec.reconstruct(amps[0], DIV, init="random", n_starts=3, seed=7)
    r2 = rec.reconstruct(amps[0], DIV, init="random", n_starts=3, seed=7)
    assert np.array_equal(r1.coefficients, r2.coefficients)
    assert len(r1.all_objectives) == 3
    assert r1.objective == min(r1.all_objectives) == r1.all_objectives[r1.start]


def test_batch_and_explicit_start(small_aberrations):
    truth, amps = small_aberrations
    rec = LbfgsReconstructor(25)
    results = rec.reconstruct_batch(amps[:2], DIV, init=truth[:2] + 0.01)
    assert len(results) == 2
    for r, a in zip(results, truth[:2], strict=True):
        assert residual_rms(r.coefficients, a) < 1e-3


def test_bad_arguments_raise():
    with pytest.raises(ValueError):
        LbfgsReconstructor(3)
    rec = LbfgsReconstructor(10, shape=(32, 32), pupil_pixels=32)
    with pytest.raises(ValueError, match="diversities"):
        rec.reconstruct(np.ones((3, 32, 32)), [0.0, 0.5])
    with pytest.raises(ValueError, match="amplitudes"):
        rec.reconstruct(np.ones((3, 16, 16)), DIV)
    with pytest.raises(ValueError, match="starts"):
        rec.reconstruct(np.ones((3, 32, 32)), DIV, n_starts=0)
    assert default_pupil_pixels(25) < default_pupil_pixels(100)


@pytest.mark.parametrize("n_pupil", [32, 31])  # even: the fused MFT path; odd: generic autograd
@pytest.mark.parametrize("shared", [True, False])
def test_direct_gradient_matches_autograd(n_pupil, shared):
    m = PhaseDiversityModel(12, n_pupil, (24, 24), 0.5, dtype=torch.float64)
    gen = torch.Generator().manual_seed(n_pupil)
    data = m.amplitude(torch.randn(1, 12, generator=gen, dtype=torch.float64) * 0.2, DIV)[0]
    obj = NCCObjective(m, data, DIV, shared_shift=shared)
    a = (torch.randn(2, 12, generator=gen, dtype=torch.float64) * 0.2).requires_grad_()
    value = obj(a)
    (grad,) = torch.autograd.grad(value.sum(), a)
    value2, grad2 = obj.value_and_grad(a)
    assert torch.allclose(value, value2, atol=1e-12)
    assert torch.allclose(grad, grad2, atol=1e-10)
    # and both are the derivative: a central difference along a random direction
    d = torch.randn(2, 12, generator=gen, dtype=torch.float64)
    h = 1e-6
    fd = (obj(a.detach() + h * d) - obj(a.detach() - h * d)) / (2 * h)
    assert torch.allclose(fd, (grad2 * d).sum(dim=1), rtol=1e-4, atol=1e-7)


def _rosenbrock(x):
    f = np.sum(100 * (x[:, 1:] - x[:, :-1] ** 2) ** 2 + (1 - x[:, :-1]) ** 2, axis=1)
    g = np.zeros_like(x)
    g[:, :-1] += -400 * x[:, :-1] * (x[:, 1:] - x[:, :-1] ** 2) - 2 * (1 - x[:, :-1])
    g[:, 1:] += 200 * (x[:, 1:] - x[:, :-1] ** 2)
    return f, g


def _torch_lbfgs_rosenbrock(start):
    p = torch.tensor(start, requires_grad=True)
    opt = torch.optim.LBFGS(
        [p],
        lr=1,
        max_iter=200,
        tolerance_grad=1e-7,
        tolerance_change=1e-9,
        history_size=100,
        line_search_fn="strong_wolfe",
    )
    n = 0

    def closure():
        nonlocal n
        n += 1
        f, g = _rosenbrock(p.detach().numpy()[None])
        p.grad = torch.tensor(g[0])
        return torch.tensor(f[0])

    opt.step(closure)
    return n, p


def test_batched_lbfgs_follows_torch_lbfgs_problem_by_problem():
    from calibration.batched_lbfgs import LbfgsOptions, minimise_batch

    x0 = np.random.default_rng(0).normal(size=(5, 6))
    calls = []

    def evaluate(idx, x):
        calls.append(len(idx))
        return _rosenbrock(x)

    solutions = minimise_batch(evaluate, x0, LbfgsOptions(max_iter=200))
    assert calls[0] == 5 and max(calls) == 5  # one batched call per round
    for start, sol in zip(x0, solutions, strict=True):
        n, p = _torch_lbfgs_rosenbrock(start)
        assert sol.evaluations == n
        assert np.allclose(sol.x, p.detach().numpy(), atol=1e-7)
        assert np.allclose(sol.x, 1.0, atol=1e-4)


@pytest.mark.slow  # seconds of work: the README's command stays under 3 min
def test_a_batch_of_samples_gives_what_each_gives_alone(small_aberrations):
    truth, amps = small_aberrations
    rec = LbfgsReconstructor(25, shared_shift=True)  # batching, not the pointing: the cheaper model
    together = rec.reconstruct_batch(amps, DIV, init="random", n_starts=2, seed=3)
    for i, r in enumerate(together):
        alone = rec.reconstruct(amps[i], DIV, init="random", n_starts=2, seed=3 + i)
        assert residual_rms(r.coefficients, truth[i]) < 1e-3
        assert residual_rms(r.coefficients, alone.coefficients) < 5e-4  # float32 rounding differs in a batch


def test_a_cancel_stops_the_search_at_its_next_evaluation(small_aberrations):
    """A job's cancel (or the daemon's SIGTERM) ends a reconstruction within one objective evaluation,
    in the thread that asked, and nowhere else."""
    import threading

    from aoctl.core.cancel import abort_when
    from aoctl.core.errors import Cancelled

    _, amps = small_aberrations
    rec = LbfgsReconstructor(25)
    asked = [0]

    def should_abort() -> bool:
        asked[0] += 1
        return asked[0] > 3

    with abort_when(should_abort, "stopped by the test"), pytest.raises(Cancelled, match="stopped by the test"):
        rec.reconstruct(amps[0], DIV)
    assert asked[0] == 4  # once per evaluation: three ran, the fourth was refused

    other: list = []  # a reconstruction on another thread does not see this thread's cancel
    with abort_when(lambda: True):
        t = threading.Thread(target=lambda: other.append(rec.reconstruct(amps[0], DIV)))
        t.start()
        t.join()
    assert len(other) == 1 and other[0].objective < -2.99
