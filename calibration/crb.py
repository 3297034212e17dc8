"""Cramer-Rao bound of a phase-diversity measurement: the best RMS error any unbiased estimator can reach.

Plane k records mu_k = flux_k |E_k(a)|^2 + background_k (electrons) with independent
noise of variance mu_k + read_noise^2 per pixel (photons and read noise; for pure
photon noise this is the Poisson Fisher information).  The Fisher information of the
parameters theta = (tip, tilt, a_4 ... a_N, flux_k, background_k) is

    F = sum_pixels (d mu / d theta) (d mu / d theta)^T / variance,

and the bound on the wavefront modes is the a_4 ... a_N block of F^-1: the position,
flux and background are unknown to the estimator as well (nuisance parameters).  With
`per_plane_pointing` the position is each plane's own (tip, tilt)_k, as the frame objective
fits it by default, in place of the one shared pair: 2K nuisance parameters instead of 2.
Its trace is the least mean square error of the wavefront in waves^2 (Noll modes are
orthonormal).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from aoctl.core.optics.imaging import PhaseDiversityModel

FIRST_MODE = 3  # coefficient index of Noll j = 4
FIRST_FITTED = 1  # tip and tilt are fitted as nuisance parameters


def fisher_information(
    model: PhaseDiversityModel,
    coefficients: np.ndarray,
    diversity: Sequence[float],
    photons: float | Sequence[float],
    background: float = 0.0,
    read_noise: float = 0.0,
    per_plane_pointing: bool = False,
) -> np.ndarray:
    """F over (a_2 ... a_N, flux_k, background_k), with `photons` per plane on the frame (electrons);
    with `per_plane_pointing` over (a_4 ... a_N, (tip, tilt)_k, flux_k, background_k), each plane's
    pointing starting at the coefficients' own tip and tilt."""
    factor = model.diversity_factor(diversity)
    n_k = factor.shape[0]
    a0 = torch.as_tensor(np.asarray(coefficients, float)[None], dtype=model.dtype, device=model.device)
    first = FIRST_MODE if per_plane_pointing else FIRST_FITTED
    n_modes = model.n_modes - first

    def intensity(free: torch.Tensor) -> torch.Tensor:
        a = torch.cat([a0[:, :first], free[None, :n_modes]], dim=1)
        tilt = free[n_modes:].reshape(1, n_k, 2) if per_plane_pointing else None
        return model.intensity(a, factor, tilt)[0]  # (K, H, W)

    free = a0[0, first:].clone()
    if per_plane_pointing:
        free = torch.cat([free, a0[0, 1:3].repeat(n_k)])
    base = intensity(free).detach()
    jac = torch.autograd.functional.jacobian(intensity, free, vectorize=True, strategy="forward-mode")  # (K, H, W, P)
    flux = torch.as_tensor(np.broadcast_to(np.asarray(photons, float), (n_k,)).copy(), dtype=model.dtype)
    flux = flux / base.sum(dim=(-2, -1))
    mu = flux[:, None, None] * base + background
    variance = mu + read_noise**2
    n_a = free.numel()
    columns = [(flux[:, None, None, None] * jac).reshape(-1, n_a)]
    d_flux = torch.zeros(n_k, *base.shape, dtype=model.dtype)
    d_background = torch.zeros_like(d_flux)
    for k in range(n_k):
        d_flux[k, k] = base[k]
        d_background[k, k] = 1.0
    columns += [d_flux.reshape(n_k, -1).T, d_background.reshape(n_k, -1).T]
    d = torch.cat(columns, dim=1).double()  # (pixels, P + 2K)
    w = (1.0 / variance).reshape(-1).double()
    return (d.T * w) @ d


def mode_covariance(fisher: np.ndarray | torch.Tensor, n_modes: int, per_plane_pointing: bool = False) -> np.ndarray:
    """The bound on the covariance of a_4 ... a_N (waves^2), nuisance parameters marginalised."""
    f = torch.as_tensor(fisher, dtype=torch.float64)
    inverse = torch.linalg.inv(f)
    first = FIRST_MODE if per_plane_pointing else FIRST_FITTED
    lo, hi = FIRST_MODE - first, n_modes - first
    return inverse[lo:hi, lo:hi].numpy()


def crb_rms(
    model: PhaseDiversityModel,
    coefficients: np.ndarray,
    diversity: Sequence[float],
    photons: float | Sequence[float],
    background: float = 0.0,
    read_noise: float = 0.0,
    per_plane_pointing: bool = False,
) -> float:
    """The least RMS wavefront error (waves, Noll j >= 4) of an unbiased estimator."""
    f = fisher_information(model, coefficients, diversity, photons, background, read_noise, per_plane_pointing)
    return float(np.sqrt(np.trace(mode_covariance(f, model.n_modes, per_plane_pointing))))
