"""A mirrored or turned focal camera, found from the calibration's own updates (no registration)."""

import numpy as np
import pytest

from aoctl.control.orientation import check_orientation, coefficient_map
from aoctl.core.optics.zernike import noll_to_nm, zernike_basis

M = 28  # whole radial orders (up to 6): a turned mode stays within its order


def test_the_maps_are_the_symmetries_of_the_zernike_modes():
    assert np.allclose(coefficient_map(M, False, 0.0), np.eye(M), atol=1e-6)
    mirror = coefficient_map(M, True, 0.0)
    assert np.allclose(mirror @ mirror, np.eye(M), atol=1e-6)
    # mirrored left-right (x -> -x): cos(m theta) keeps its sign for even m, sin(m theta) for odd m
    for j in range(2, M + 1):
        n, m = noll_to_nm(j)
        cosine = m >= 0
        keeps = (abs(m) % 2 == 0) == cosine if m else True
        assert mirror[j - 1, j - 1] == pytest.approx(1.0 if keeps else -1.0, abs=1e-6), j
    quarter = coefficient_map(M, False, 90.0)
    assert np.allclose(np.linalg.matrix_power(quarter, 4), np.eye(M), atol=1e-5)
    assert np.allclose(coefficient_map(M, False, 30.0) @ coefficient_map(M, False, 60.0), quarter, atol=1e-5)
    # astigmatism turned by 45 degrees: Z_6 (0/90) becomes +-Z_5 (45 deg), an m = 2 rotation by 90 degrees
    assert abs(coefficient_map(M, False, 45.0)[4, 5]) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("flip, angle", [(False, 20.0), (True, -45.0), (True, 135.0)])
def test_the_map_is_the_zernike_fit_of_the_modes_as_the_camera_sees_them(flip, angle):
    """Independently of the map's formulas: each Z_j sampled at M^-1 r (as sim/bench.py's camera sees the
    pupil), fitted on the modes by least squares."""
    n = 64
    y, x = (np.mgrid[0:n, 0:n] + 0.5 - n / 2) / (n / 2)
    inside = x * x + y * y <= 1.0
    t = np.deg2rad(angle)
    m_inv = np.linalg.inv(
        np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]) @ np.diag([-1.0 if flip else 1.0, 1])
    )
    xs, ys = m_inv[0, 0] * x + m_inv[0, 1] * y, m_inv[1, 0] * x + m_inv[1, 1] * y
    basis = zernike_basis(M, x[inside], y[inside]).T
    seen = zernike_basis(M, xs[inside], ys[inside]).T
    assert np.allclose(coefficient_map(M, flip, angle), np.linalg.lstsq(basis, seen, rcond=None)[0], atol=1e-9)


def updates(seed: int, count: int = 2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = rng.normal(0.0, 0.05, (count, M)) / np.maximum([noll_to_nm(j)[0] for j in range(1, M + 1)], 1)
    u[:, :3] = 0.0
    return u


@pytest.mark.parametrize("flip, angle", [(True, 0.0), (False, 90.0), (False, 20.0), (True, -45.0)])
def test_a_camera_seen_mirrored_or_turned_is_suspected(flip, angle):
    u = updates(1)
    noise = np.random.default_rng(2).normal(0.0, 0.002, u.shape)
    d = u @ coefficient_map(M, flip, angle).T + noise  # the reconstruction's change, in the camera's frame
    check = check_orientation(u, d)
    assert check.suspected and check.flip_x == flip and check.rotation_deg == pytest.approx(angle)
    assert ("mirrored" in check.summary()) == flip


def test_a_camera_as_configured_is_not_suspected_even_with_a_poor_reconstruction():
    u = updates(3)
    assert not check_orientation(u, u + np.random.default_rng(4).normal(0.0, 0.002, u.shape)).suspected
    # a reconstruction that explains its change poorly points to no orientation at all
    wild = u + np.random.default_rng(5).normal(0.0, 0.05, u.shape)
    assert not check_orientation(u, wild).suspected
    assert check_orientation(np.zeros((1, M)), u[:1]) is None
