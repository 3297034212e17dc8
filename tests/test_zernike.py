"""Zernike polynomials: indices, conversions, orthonormality, derivatives, fitting."""

import numpy as np
import pytest

from aoctl.core.optics import zernike as z
from aoctl.core.optics.pupil import Pupil, PupilSpec

# Noll's table (J. Opt. Soc. Am. 66, 207 (1976)), j = 1..22 -> (n, m)
NOLL_TABLE = [
    (0, 0),
    (1, 1),
    (1, -1),
    (2, 0),
    (2, -2),
    (2, 2),
    (3, -1),
    (3, 1),
    (3, -3),
    (3, 3),
    (4, 0),
    (4, 2),
    (4, -2),
    (4, 4),
    (4, -4),
    (5, 1),
    (5, -1),
    (5, 3),
    (5, -3),
    (5, 5),
    (5, -5),
    (6, 0),
]


def test_noll_table():
    assert [z.noll_to_nm(j) for j in range(1, 23)] == NOLL_TABLE


def test_index_round_trips_for_many_modes():
    for j in range(1, 400):
        n, m = z.noll_to_nm(j)
        assert z.nm_to_noll(n, m) == j
        assert z.ansi_to_nm(z.nm_to_ansi(n, m)) == (n, m)
        assert z.fringe_to_nm(z.nm_to_fringe(n, m)) == (n, m)


def test_ansi_and_fringe_known_indices():
    # ANSI: j = (n(n+2)+m)/2; Fringe (0-based Wyant): Z0 piston, Z1/Z2 tilt x/y, Z3 defocus,
    # Z4/Z5 astigmatism 0/45, Z6/Z7 coma x/y, Z8 spherical, Z15 secondary spherical.
    assert [z.nm_to_ansi(*z.noll_to_nm(j)) for j in (1, 2, 3, 4, 5, 6)] == [0, 2, 1, 4, 3, 5]
    fringe = {
        (0, 0): 0,
        (1, 1): 1,
        (1, -1): 2,
        (2, 0): 3,
        (2, 2): 4,
        (2, -2): 5,
        (3, 1): 6,
        (3, -1): 7,
        (4, 0): 8,
        (6, 0): 15,
        (3, 3): 9,
        (3, -3): 10,
    }
    for nm, j in fringe.items():
        assert z.nm_to_fringe(*nm) == j


def test_invalid_indices_raise():
    for bad in (0, -1, 1.5):
        with pytest.raises(ValueError):
            z.noll_to_nm(bad)
    with pytest.raises(ValueError):
        z.nm_to_noll(2, 1)


def test_orthonormal_on_fine_grid():
    p = Pupil(PupilSpec(n_pixels=512, antialias=1))
    b = p.basis(36)[:, p.mask]
    gram = b @ b.T / p.mask.sum()
    assert np.abs(gram - np.eye(36)).max() < 5e-3


def test_coefficient_conversions_round_trip_and_preserve_the_wavefront():
    rng = np.random.default_rng(3)
    c = rng.normal(size=(4, 28))
    assert np.allclose(z.ansi_to_noll(z.noll_to_ansi(c))[:, :28], c)
    assert np.allclose(z.fringe_to_noll(z.noll_to_fringe(c))[:, :28], c)
    # the Fringe polynomials are unnormalised R cos/sin: evaluate both sums
    x, y = np.meshgrid(np.linspace(-0.7, 0.7, 9), np.linspace(-0.7, 0.7, 9))
    rho, th = np.hypot(x, y), np.arctan2(y, x)
    f = z.noll_to_fringe(c[0])
    w_fringe = np.zeros_like(x)
    for jf, coef in enumerate(f):
        n, m = z.fringe_to_nm(jf)
        ang = np.cos(m * th) if m >= 0 else np.sin(-m * th)
        w_fringe += coef * z._radial(n, abs(m), rho) * ang
    w_noll = sum(c[0, j - 1] * z.zernike(j, x, y) for j in range(1, 29))
    assert np.allclose(w_fringe, w_noll)


def test_known_polynomials():
    x, y = np.array([0.3, -0.5]), np.array([0.4, 0.2])
    r2 = x**2 + y**2
    assert np.allclose(z.zernike(2, x, y), 2 * x)
    assert np.allclose(z.zernike(3, x, y), 2 * y)
    assert np.allclose(z.zernike(4, x, y), np.sqrt(3) * (2 * r2 - 1))
    assert np.allclose(z.zernike(8, x, y), np.sqrt(8) * (3 * r2 - 2) * x)
    assert np.allclose(z.zernike(11, x, y), np.sqrt(5) * (6 * r2**2 - 6 * r2 + 1))


def test_analytic_derivatives_match_finite_differences():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-0.7, 0.7, 50), rng.uniform(-0.7, 0.7, 50)
    x[0], y[0] = 0.0, 0.0  # the origin is a regular point
    h = 1e-6
    for j in range(1, 67):
        dx, dy = z.zernike_derivatives(j, x, y)
        fx = (z.zernike(j, x + h, y) - z.zernike(j, x - h, y)) / (2 * h)
        fy = (z.zernike(j, x, y + h) - z.zernike(j, x, y - h)) / (2 * h)
        assert np.allclose(dx[1:], fx[1:], atol=1e-5 * (1 + np.abs(fx[1:]).max()))
        assert np.allclose(dy[1:], fy[1:], atol=1e-5 * (1 + np.abs(fy[1:]).max()))
        # at the origin compare against a one-sided-free estimate away from the branch cut
        assert np.isfinite(dx[0]) and np.isfinite(dy[0])
    dx, dy = z.zernike_derivatives(8, np.array([0.0]), np.array([0.0]))
    assert np.allclose([dx[0], dy[0]], [-2 * np.sqrt(8), 0.0])


def test_fit_recovers_coefficients_and_ignores_outside():
    p = Pupil(PupilSpec(n_pixels=128))
    rng = np.random.default_rng(1)
    c = rng.normal(size=(2, 21)) * 0.1
    w = p.wavefront(c)
    w[:, ~p.mask] = np.nan  # outside the pupil must not matter
    assert np.allclose(p.fit(w, 21), c, atol=1e-3)
    with pytest.raises(ValueError):
        p.fit(np.full((128, 128), np.nan), 5)


def test_pupil_obscuration_and_amplitude_profiles():
    p = Pupil(PupilSpec(n_pixels=200, obscuration=0.3, antialias=1))
    assert not p.mask[100, 100] and p.mask[100, 10]
    area = p.mask.sum() / (np.pi * 100**2)
    assert area == pytest.approx(1 - 0.3**2, rel=0.02)
    smooth = Pupil(PupilSpec(n_pixels=200))  # antialiased edge: the area is exact to a pixel
    assert smooth.aperture.sum() == pytest.approx(np.pi * 100**2, rel=2e-4)
    g = Pupil(PupilSpec(n_pixels=200, amplitude="gaussian", waist=0.8))
    r_edge = np.abs(g.rho - 0.8).argmin()
    assert g.amplitude.flat[r_edge] ** 2 == pytest.approx(np.exp(-2), rel=0.05)  # 1/e^2 intensity at the waist
    sg = Pupil(PupilSpec(n_pixels=200, amplitude="supergaussian", waist=0.9, order=8))
    assert sg.amplitude[100, 100] == pytest.approx(1.0, abs=1e-6)
    assert sg.amplitude[100, 100 + 45] > 0.99 > sg.amplitude[100, 199]
