"""Objective for recorded camera frames: the frame itself is modelled, nothing is thrown away.

Plane k of a sample is modelled as  model_k = flux_k |E_k(a)|^2 + background_k  on the
camera's own pixels, with E_k the focal field of the Noll coefficients a (tip and tilt
included: they place the spot on the camera, to a fraction of a pixel, without shifting
the data).  For given a, flux_k and background_k are solved in closed form by weighted
least squares, so the objective is a function of a alone:

    f(a) = sum_k chi2_k(a) / V,   chi2_k = sum_pixels w (model_k - frame_k)^2,

with w = 1 / variance per pixel (0 on masked pixels: saturated, hot, dead) and V the
weighted variance of the frames about their means, so that 0 <= f <= 1 (the fraction of
the frames' weighted variance the model leaves unexplained).  With w from the camera's
noise (photons + read noise) this is the Gaussian likelihood of the frames, up to
constants.  By the envelope theorem the gradient is taken at the solved flux and
background: df/dI = 2 w flux r / V per pixel, with r = model - frame.

Pointing: with `plane_tilt` (S, K, 2) each plane gets its own tip and tilt (waves of Z_2,
Z_3) on top of a's, the place the beam was at when that plane was exposed; the gradient
then has a part for them too.  The aberration's own tip/tilt is then no longer observable
apart from the planes' and is held at 0 by the caller.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from aoctl.core.optics.imaging import PhaseDiversityModel

from .objective import sample_rows

TIP, TILT = 1, 2  # coefficient indices of Noll j = 2 (x, columns) and j = 3 (y, rows)


def tilt_per_pixel(pixel_scale: float) -> float:
    """Waves of Noll Z_2 (or Z_3) that move the spot by one focal pixel (+x, or +y).

    Z_2 = 2 rho cos(theta) puts a slope of 4 a waves per pupil diameter, i.e. 4 a lambda F/D.
    """
    return float(pixel_scale) / 4.0


def total_intensity(model: PhaseDiversityModel) -> float:
    """Sum of |E|^2 over an unbounded grid of the model's focal pixels (Parseval).

    The pupil has n samples across D (spacing D / n) and the focal pixels are p lambda F/D,
    so the sum over all pixels is n^2 / p^2 times the pupil's sum of A^2.
    """
    n, p = model.pupil.n_pixels, model.pixel_scale
    return float(np.sum(model.pupil.amplitude**2)) * n * n / (p * p)


@dataclass
class PlaneFit:
    """The closed-form part of a fit, per row and plane (S, K): flux, background, chi2."""

    flux: torch.Tensor
    background: torch.Tensor
    chi2: torch.Tensor
    r2: torch.Tensor  # fraction of the plane's weighted variance explained
    inside: torch.Tensor  # fraction of the model's light that falls on the frame
    pixels: torch.Tensor  # usable (non-zero weight) pixels


class FrameObjective:
    """f(a) against recorded frames (D, K, H, W) with per-pixel weights (D, K, H, W)."""

    def __init__(
        self,
        model: PhaseDiversityModel,
        frames: np.ndarray | torch.Tensor,
        weights: np.ndarray | torch.Tensor,
        diversity: Sequence[float] | torch.Tensor,
    ) -> None:
        as_t = lambda x: torch.as_tensor(x, dtype=model.dtype, device=model.device)  # noqa: E731
        data, w = np.asarray(frames, dtype=np.float64), np.asarray(weights, dtype=np.float64)
        if data.ndim == 3:
            data, w = data[None], w[None]
        if data.ndim != 4 or tuple(data.shape[-2:]) != model.shape or w.shape != data.shape:
            raise ValueError(
                f"frames and weights must both be (D, K, {model.shape[0]}, {model.shape[1]}), "
                f"got {tuple(data.shape)} and {tuple(w.shape)}"
            )
        self.model = model
        self.factor = model.diversity_factor(diversity)
        if self.factor.shape[0] != data.shape[1]:
            raise ValueError(f"{self.factor.shape[0]} diversities for {data.shape[1]} planes")
        # Scales keep float32 sums far from overflow whatever the units: the frames of a
        # sample divided by their peak (weights times its square: chi2 unchanged), the
        # model's |E|^2 by the unaberrated peak (the flux takes it back).
        scale = np.maximum(np.abs(data).reshape(len(data), -1).max(axis=1), np.finfo(float).tiny)
        data, w = as_t(data / scale[:, None, None, None]), as_t(w * (scale**2)[:, None, None, None])
        self._scale = as_t(scale)
        self._model_scale = 1.0 / float(np.sum(model.pupil.amplitude)) ** 2
        self.data, self.weights = data, w
        sw = w.sum(dim=(-2, -1))
        if torch.any(sw <= 0):
            raise ValueError("a plane has no usable pixel (all weights zero)")
        self._sw = sw
        self._pixels = (w > 0).sum(dim=(-2, -1))
        self._si = (w * data).sum(dim=(-2, -1))
        mean = self._si / sw
        self._variance = (w * (data - mean[..., None, None]) ** 2).sum(dim=(-2, -1))  # (D, K)
        self._norm = self._variance.sum(dim=1).clamp_min(torch.finfo(model.dtype).tiny)  # (D,)
        self._total = total_intensity(model)

    @property
    def n_samples(self) -> int:
        return self.data.shape[0]

    @property
    def n_planes(self) -> int:
        return self.data.shape[1]

    def _rows(self, rows: Sequence[int] | None, count: int) -> list[int]:
        return sample_rows(rows, count, self.n_samples)

    def _solve(self, intensity: torch.Tensor, rows: list[int]):
        """Flux, background (S, K) and residual model - frame (S, K, H, W) for model |E|^2."""
        idx = torch.as_tensor(rows, device=intensity.device)
        w, data = self.weights[idx], self.data[idx]
        sw, si = self._sw[idx], self._si[idx]
        wm = w * intensity
        # the 2 x 2 normal equations in float64: their determinant cancels
        sm = wm.sum(dim=(-2, -1)).double()
        smm = (wm * intensity).sum(dim=(-2, -1)).double()
        smi = (wm * data).sum(dim=(-2, -1)).double()
        sw, si = sw.double(), si.double()
        det = (smm * sw - sm * sm).clamp_min(torch.finfo(torch.float64).tiny)
        flux = ((smi * sw - sm * si) / det).to(intensity.dtype)
        background = ((smm * si - sm * smi) / det).to(intensity.dtype)
        residual = intensity * flux[..., None, None] + background[..., None, None] - data
        return flux, background, residual, w, idx

    def fit(
        self, coefficients: torch.Tensor, rows: Sequence[int] | None = None, plane_tilt: torch.Tensor | None = None
    ) -> PlaneFit:
        """The closed-form flux and background and the quality of the match, per plane."""
        with torch.no_grad():
            amp = self.model.amplitude_vjp(coefficients, self.factor, plane_tilt)[0]
            intensity = amp * amp * self._model_scale
            rows = self._rows(rows, intensity.shape[0])
            flux, background, residual, w, idx = self._solve(intensity, rows)
            chi2 = (w * residual * residual).sum(dim=(-2, -1))
            variance = self._variance[idx].clamp_min(torch.finfo(intensity.dtype).tiny)
            inside = intensity.sum(dim=(-2, -1)) / (self._total * self._model_scale)
            scale = self._scale[idx][:, None]
        # in the frames' units: flux per unit |E|^2, background per pixel
        return PlaneFit(
            flux * scale * self._model_scale,
            background * scale,
            chi2,
            1.0 - chi2 / variance,
            inside,
            self._pixels[idx],
        )

    def __call__(
        self, coefficients: torch.Tensor, rows: Sequence[int] | None = None, plane_tilt: torch.Tensor | None = None
    ) -> torch.Tensor:
        """f per row, (S,): 0 at a perfect match, 1 for a model that explains nothing."""
        return self.value_and_grad(coefficients, rows, plane_tilt)[0]

    def value_and_grad(
        self, coefficients: torch.Tensor, rows: Sequence[int] | None = None, plane_tilt: torch.Tensor | None = None
    ):
        """f (S,) and df/da (S, n_modes), computed directly (no autograd graph).

        With `plane_tilt` (S, K, 2): f, df/da and df/dt (S, K, 2).
        """
        amp, vjp = self.model.amplitude_vjp(coefficients, self.factor, plane_tilt)
        with torch.no_grad():
            intensity = amp * amp * self._model_scale
            rows = self._rows(rows, intensity.shape[0])
            flux, _, residual, w, idx = self._solve(intensity, rows)
            weighted = w * residual
            norm = self._norm[idx]
            f = (weighted * residual).sum(dim=(-3, -2, -1)) / norm
            # dI/dA = 2 c A: df/dA = 4 c w flux r A / V
            grad_amp = weighted.mul_((4.0 * self._model_scale * flux / norm[:, None])[..., None, None]).mul_(amp)
        grads = vjp(grad_amp)
        return (f, grads) if plane_tilt is None else (f, *grads)
