"""Focal-plane propagation: FFT/MFT agreement, Airy ring, orientation, twin image, sampling."""

import numpy as np
import pytest
import torch

from aoctl.core.optics.imaging import PhaseDiversityModel
from aoctl.core.optics.propagation import Propagator
from aoctl.core.optics.pupil import Pupil, PupilSpec
from aoctl.core.optics.zernike import zernike_derivatives
from calibration.protocol import sample_coefficients

DIV = [-0.5, 0.0, 0.5]


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
def test_fft_and_mft_give_the_same_field(dtype, tol):
    rng = np.random.default_rng(0)
    a = torch.as_tensor(sample_coefficients(21, 3, rng))
    mft = PhaseDiversityModel(21, 64, (96, 80), 0.25, "mft", dtype)
    fft = PhaseDiversityModel(21, 64, (96, 80), 0.25, "fft", dtype)
    e1, e2 = mft.focal_field(a, DIV), fft.focal_field(a, DIV)
    assert e1.shape == (3, 3, 96, 80) and e1.dtype == e2.dtype
    assert (e1 - e2).abs().max() / e1.abs().max() < tol
    assert (mft.amplitude(a, DIV) - fft.amplitude(a, DIV)).abs().max() / e1.abs().max() < tol


def test_fft_path_refuses_a_non_integer_padding():
    with pytest.raises(ValueError, match="integer"):
        Propagator(100, (64, 64), 0.3, "fft")


def test_flat_wavefront_energy_and_peak():
    m = PhaseDiversityModel(4, 64, (64, 64), 0.25, dtype=torch.float64)
    e = m.focal_field(torch.zeros(1, 4), [0.0])[0, 0]
    # peak on the axis pixel, value = sum of pupil amplitude (unnormalised forward DFT)
    assert np.unravel_index(int(e.abs().argmax()), e.shape) == (32, 32)
    assert abs(e[32, 32].abs().item() - m.pupil.amplitude.sum()) < 1e-9 * m.pupil.amplitude.sum()


def test_airy_first_dark_ring_at_1_22():
    ps = 0.01
    m = PhaseDiversityModel(4, 256, (1, 401), ps, dtype=torch.float64)
    profile = m.intensity(torch.zeros(1, 4), [0.0])[0, 0, 0].numpy()
    r = (np.arange(401) - 200) * ps
    window = (r > 0.9) & (r < 1.6)
    first_zero = r[window][np.argmin(profile[window])]
    assert abs(first_zero - 1.22) < 0.015
    assert profile[window].min() / profile.max() < 1e-3


def test_tilt_moves_the_spot_towards_positive_x_and_y():
    # W = a2 Z2 = a2 * 2 x / R = 4 a2 x / D: with exp(-2 pi i u x) the peak sits at u = +4 a2.
    ps = 0.25
    m = PhaseDiversityModel(3, 64, (64, 64), ps, dtype=torch.float64)
    a = torch.tensor([[0.0, 0.5, -0.25]])
    img = m.intensity(a, [0.0])[0, 0].numpy()
    row, col = np.unravel_index(int(img.argmax()), img.shape)
    assert col - 32 == round(4 * 0.5 / ps)  # +x: larger column index
    assert row - 32 == round(4 * -0.25 / ps)  # +y is larger row index (first row is -y)


@pytest.mark.parametrize("j,axis", [(8, 1), (7, 0)])
def test_coma_moves_the_centroid_by_its_mean_slope(j, axis):
    # The first moment of |E|^2 is the aperture mean of dW/dx (waves per D) in lambda F/D.
    # Noll coma Z8 = sqrt(8)(3 rho^3 - 2 rho) cos(theta): mean dZ8/dx over the unit disk is
    # sqrt(8) (9/4 + 3/4 - 2) = sqrt(8) per radius, i.e. 2 sqrt(8) per D: light goes to +x.
    a_coma, ps, n_out = 0.05, 0.25, 512
    m = PhaseDiversityModel(j, 256, (n_out, n_out), ps, dtype=torch.float64)
    a = torch.zeros(1, j)
    a[0, j - 1] = a_coma
    img = m.intensity(a, [0.0])[0, 0].numpy()
    coord = (np.arange(n_out) - n_out // 2) * ps
    centroid = (img.sum(axis=1 - axis) * coord).sum() / img.sum()
    p = Pupil(PupilSpec(n_pixels=512, antialias=1))
    d = zernike_derivatives(j, p.x[p.mask], p.y[p.mask])[1 - axis]
    expected = 2 * a_coma * d.mean()
    assert expected > 0 and abs(2 * np.sqrt(8) * a_coma - expected) < 1e-2
    assert abs(centroid - expected) < 0.05 * expected
    # the centroid moves +x (+y), while the peak stays near the axis
    peak = np.unravel_index(int(img.argmax()), img.shape)[axis] - n_out // 2
    assert abs(peak * ps) < expected


def test_twin_image_ambiguity_and_diversity_resolves_it():
    # Twin W'(x, y) = -W(-x, -y): U' = conj(U(-x)), so E' = conj(E) and |E'| = |E| on the focal
    # plane.  A Noll mode of order n picks up -(-1)^n.  With diversity alpha the twin's plane
    # is the original's plane at -alpha: the planes swap, and the pair tells the two apart.
    from aoctl.core.optics.zernike import radial_order

    rng = np.random.default_rng(5)
    m = PhaseDiversityModel(15, 64, (64, 64), 0.25, dtype=torch.float64)
    a = sample_coefficients(15, 1, rng)[0] + 0.05
    a[:3] = 0
    twin = np.array([-((-1) ** radial_order(j)) * a[j - 1] for j in range(1, 16)])
    i1 = m.intensity(torch.tensor(a[None]), DIV)[0].numpy()
    i2 = m.intensity(torch.tensor(twin[None]), DIV)[0].numpy()
    peak = i1[1].max()
    assert np.abs(i2[1] - i1[1]).max() < 1e-9 * peak  # one plane: indistinguishable
    assert np.abs(i2[2] - i1[0]).max() < 1e-9 * peak  # the twin at +alpha is the truth at -alpha
    assert np.abs(i2[2] - i1[2]).max() > 0.05 * peak  # so diversity separates them
    assert np.abs(i2[0] - i1[0]).max() > 0.05 * peak


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_batched_float32_matches_float64_and_is_differentiable():
    rng = np.random.default_rng(2)
    a = sample_coefficients(10, 4, rng)
    m64 = PhaseDiversityModel(10, 32, (24, 24), 0.5, dtype=torch.float64)
    m32 = PhaseDiversityModel(10, 32, (24, 24), 0.5, dtype=torch.float32)
    x64 = m64.amplitude(torch.tensor(a), DIV)
    x32 = m32.amplitude(torch.tensor(a), DIV)
    assert x32.shape == (4, 3, 24, 24) and x32.dtype == torch.float32
    assert (x64 - x32.double()).abs().max() / x64.max() < 1e-5
    small = PhaseDiversityModel(6, 16, (10, 12), 0.5, dtype=torch.float64)
    c = torch.tensor(sample_coefficients(6, 2, rng), requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: small.amplitude(t, DIV), (c,))
    assert torch.autograd.gradcheck(lambda t: small.intensity(t, DIV), (c,))
    odd = PhaseDiversityModel(6, 15, (10, 12), 0.5, dtype=torch.float64)  # generic autograd path
    assert torch.autograd.gradcheck(lambda t: odd.amplitude(t, DIV), (c,))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    a = torch.tensor(sample_coefficients(15, 2, np.random.default_rng(0)))
    cpu = PhaseDiversityModel(15, 64, (64, 64), 0.25, dtype=torch.float64)
    gpu = PhaseDiversityModel(15, 64, (64, 64), 0.25, dtype=torch.float64, device="cuda")
    assert (cpu.amplitude(a, DIV) - gpu.amplitude(a, DIV).cpu()).abs().max() < 1e-9 * 64 * 64


def test_sampling_of_the_default_model_against_a_finer_grid():
    """Images at the protocol's strongest aberrations (s = 1): the model grid vs 512 pixels.

    Coarse grids alias high-order modes near the pupil edge; the error must fall with
    sampling and the default (128 px at 25 modes) must stay well under 1 %.
    """
    from calibration.lbfgs import default_pupil_pixels
    from calibration.protocol import radial_orders

    rng = np.random.default_rng(1)
    a = np.zeros((3, 25))
    a[:, 3:] = rng.uniform(-1, 1, (3, 22)) / radial_orders(25)[3:]  # s = 1

    def images(n):
        m = PhaseDiversityModel(25, n, (128, 128), 0.25, dtype=torch.float64)
        x = m.amplitude(torch.tensor(a), DIV).numpy()
        return x / np.sqrt((x**2).sum(axis=(-2, -1), keepdims=True))

    truth = images(512)
    err = {n: np.sqrt(((images(n) - truth) ** 2).sum(axis=(-2, -1))).mean() for n in (64, 128, 256)}
    assert err[64] > err[128] > err[256]
    assert err[default_pupil_pixels(25)] < 1e-2


def test_the_models_wavefront_is_the_pupils():
    pupil = Pupil(PupilSpec(n_pixels=64))
    model = PhaseDiversityModel(15, pupil, (32, 32), 0.5, dtype=torch.float64)
    a = sample_coefficients(15, 2, np.random.default_rng(3))
    np.testing.assert_allclose(model.wavefront(a).numpy(), pupil.wavefront(a), atol=1e-12)
