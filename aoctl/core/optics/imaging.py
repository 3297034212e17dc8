"""Phase-diversity imaging model: Noll coefficients -> focal images on K diversity planes.

Plane k has the pupil field A exp(2 pi i (W + alpha_k Z_4 + t_k . (Z_2, Z_3))), with W,
alpha_k and t_k in waves, propagated to the focal grid.  t_k is the plane's own pointing
(`plane_tilt`, optional, (S, K, 2)): the beam moves between the exposures of one
diversity set, so each plane lands at its own place on the camera.  `amplitude` = |E|
(what the network and the objective take), `intensity` = |E|^2 (what a camera records).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .propagation import Method, Propagator, SymmetricMft, fold_order
from .pupil import Pupil, PupilSpec

DEFOCUS_INDEX = 4  # Noll j of the diversity mode


def _fast_forward(w: torch.Tensor, factor: torch.Tensor, mft: SymmetricMft):
    """|MFT(exp(2 pi i W) * factor)|: (H, S*K, W), and what the backward needs.

    W: (N, S, 1, N) waves, or (N, S, K, N) with each plane's own pointing; factor: planar
    (N, 2, 1, K, N); both in the MFT's fold order.
    """
    phase = (2 * math.pi) * w
    c, s = torch.cos(phase), torch.sin(phase)
    fr, fi = factor[:, 0], factor[:, 1]
    n, n_s, n_k = w.shape[0], w.shape[1], factor.shape[3]
    u = w.new_empty((n, 2, n_s, n_k, n))
    torch.mul(c, fr, out=u[:, 0]).addcmul_(s, fi, value=-1.0)
    torch.mul(c, fi, out=u[:, 1]).addcmul_(s, fr)
    u = u.view(n, 2, n_s * n_k, n)
    e = mft.forward(u)  # (H, 2, B, W)
    amp = torch.hypot(e[:, 0], e[:, 1])
    return amp, (u, e, amp, (n_s, n_k))


def _fast_backward(grad_amp: torch.Tensor, saved, mft: SymmetricMft, per_plane: bool = False) -> torch.Tensor:
    """dL/dW (N, S, 1, N) from dL/dA (H, S*K, W); with `per_plane`, each plane's (N, S, K, N).

    G_E = dA E / |E|, G_u = MFT^T G_E, dL/dW = 2 pi sum_k Im(G_u conj(u)).
    """
    u, e, amp, sk = saved
    g_e = e * (grad_amp / amp.clamp_min(torch.finfo(amp.dtype).tiny))[:, None]
    g_u = mft.adjoint(g_e)
    g_w = g_u[:, 1] * u[:, 0]
    g_w -= g_u[:, 0] * u[:, 1]  # Im(G_u conj(u)), (N, B, N)
    n = g_w.shape[0]
    g_w = g_w.view(n, *sk, n)
    return (2 * math.pi) * (g_w if per_plane else g_w.sum(dim=2, keepdim=True))


class _FastAmplitude(torch.autograd.Function):
    """Autograd wrapper of the fused amplitude path (forward and backward written by hand)."""

    @staticmethod
    def forward(ctx, w, factor, mft):  # noqa: D102
        amp, saved = _fast_forward(w, factor, mft)
        ctx.saved, ctx.mft = saved, mft
        return amp

    @staticmethod
    def backward(ctx, grad_amp):  # noqa: D102
        return _fast_backward(grad_amp, ctx.saved, ctx.mft), None, None


class PhaseDiversityModel:
    """Batched, differentiable images of a Zernike wavefront on several defocus planes."""

    def __init__(
        self,
        n_modes: int,
        pupil: Pupil | PupilSpec | int = 128,
        shape: tuple[int, int] = (128, 128),
        pixel_scale: float = 0.25,
        method: Method = "mft",
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
    ) -> None:
        if n_modes < 1:
            raise ValueError(f"n_modes must be >= 1, got {n_modes}")
        if isinstance(pupil, int):
            pupil = Pupil(PupilSpec(n_pixels=pupil))
        elif isinstance(pupil, PupilSpec):
            pupil = Pupil(pupil)
        self.pupil, self.n_modes = pupil, int(n_modes)
        self.dtype, self.device = dtype, torch.device(device)
        self.propagator = Propagator(pupil.n_pixels, shape, pixel_scale, method, dtype, device)
        n = pupil.n_pixels
        # Full-grid bases (zero outside the aperture): no scatter in the hot path.
        basis = pupil.basis(max(self.n_modes, DEFOCUS_INDEX)).reshape(-1, n * n)
        self._basis = torch.as_tensor(basis[: self.n_modes], dtype=dtype, device=self.device)
        self._defocus = torch.as_tensor(basis[DEFOCUS_INDEX - 1], dtype=dtype, device=self.device)
        self._tilt = torch.as_tensor(basis[1:3], dtype=dtype, device=self.device)  # Z_2 (x), Z_3 (y): (2, N*N)
        self._amplitude = torch.as_tensor(pupil.amplitude.reshape(-1), dtype=dtype, device=self.device)
        self._fast = None
        if method == "mft" and n % 2 == 0:
            self._fast = SymmetricMft(n, self.shape, pixel_scale, dtype, self.device)
            order = torch.as_tensor(fold_order(n), device=self.device)
            folded = self._basis.view(-1, n, n)[:, order][:, :, order]
            self._fold_order = order
            self._basis_folded = folded.reshape(self.n_modes, n * n)  # (M, N*N)
            tilt = self._tilt.view(2, n, n)[:, order][:, :, order]
            self._tilt_folded = tilt.reshape(2, n * n)

    @property
    def shape(self) -> tuple[int, int]:
        return self.propagator.shape

    @property
    def pixel_scale(self) -> float:
        return self.propagator.pixel_scale

    def diversity_factor(self, diversity: torch.Tensor | np.ndarray | list[float]) -> torch.Tensor:
        """A exp(2 pi i alpha_k Z_4) on the pupil grid, (K, N*N) complex; reuse it across calls."""
        alpha = torch.as_tensor(np.asarray(diversity, float), dtype=self.dtype, device=self.device)
        if alpha.ndim != 1:
            raise ValueError("diversity must be a 1-D sequence of waves of Z_4")
        phase = 2 * math.pi * alpha[:, None] * self._defocus[None, :]
        return torch.polar(self._amplitude.expand_as(phase), phase)

    def wavefront(self, coefficients: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Pupil wavefront maps (S, N, N) in waves (zero outside the aperture) for coefficients (S, n_modes)."""
        n = self.pupil.n_pixels
        return (self._coefficients(coefficients) @ self._basis).view(-1, n, n)

    def focal_field(
        self, coefficients: torch.Tensor, diversity: torch.Tensor, plane_tilt: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Complex focal fields (S, K, H, W) for coefficients (S, n_modes) in waves.

        `diversity` is either alpha (K,) in waves or a precomputed `diversity_factor`;
        `plane_tilt` (S, K, 2) waves of (Z_2, Z_3) added on each plane (its own pointing).
        """
        a = self._coefficients(coefficients)
        factor = self._factor(diversity)
        w = (a @ self._basis)[:, None, :]  # (S, 1, N*N) waves
        if plane_tilt is not None:
            w = w + self._plane_tilt(plane_tilt, a.shape[0], factor.shape[0]) @ self._tilt  # (S, K, N*N)
        u = torch.polar(torch.ones_like(w), 2 * math.pi * w) * factor[None]
        n = self.pupil.n_pixels
        return self.propagator(u.view(u.shape[:2] + (n, n)))

    def intensity(
        self, coefficients: torch.Tensor, diversity: torch.Tensor, plane_tilt: torch.Tensor | None = None
    ) -> torch.Tensor:
        e = self.focal_field(coefficients, diversity, plane_tilt)
        return e.real**2 + e.imag**2

    def amplitude(self, coefficients: torch.Tensor, diversity: torch.Tensor) -> torch.Tensor:
        """|E| (S, K, H, W); its gradient is finite everywhere (0 where E = 0).

        With the MFT and an even pupil sampling this runs a fused forward and backward
        (`_FastAmplitude`); the result is then a (S, K, H, W) view of an (H, S*K, W) array.
        """
        if self._fast is None:
            return self.focal_field(coefficients, diversity).abs()
        w, factor, shape = self._fast_inputs(coefficients, diversity)
        return _FastAmplitude.apply(w, factor, self._fast).view(shape).permute(1, 2, 0, 3)

    def amplitude_vjp(
        self, coefficients: torch.Tensor, diversity: torch.Tensor, plane_tilt: torch.Tensor | None = None
    ):
        """|E| (S, K, H, W) without autograd, and a function g -> g^T d|E|/da, (S, n_modes).

        With `plane_tilt` (S, K, 2) the function returns (g^T d|E|/da, g^T d|E|/dt), the
        second (S, K, 2).  The L-BFGS objective uses this to get its gradient without
        building a graph.
        """
        a = self._coefficients(coefficients).detach()
        tilt = None if plane_tilt is None else torch.as_tensor(plane_tilt, dtype=self.dtype, device=self.device)
        if self._fast is None:
            a = a.clone().requires_grad_(True)
            inputs = (a,) if tilt is None else (a, tilt.detach().clone().requires_grad_(True))
            with torch.enable_grad():
                amp = self.focal_field(a, diversity, None if tilt is None else inputs[1]).abs()

            def vjp(grad: torch.Tensor):
                grads = torch.autograd.grad(amp, inputs, grad, retain_graph=True)
                return grads[0] if tilt is None else grads

            return amp.detach(), vjp
        with torch.no_grad():
            w, factor, shape = self._fast_inputs(a, diversity, tilt)
            amp, saved = _fast_forward(w, factor, self._fast)
        n = self.pupil.n_pixels
        h, s, k, wd = shape

        def vjp(grad: torch.Tensor):
            with torch.no_grad():
                g_amp = grad.permute(2, 0, 1, 3).reshape(h, s * k, wd)
                if tilt is None:
                    g_w = _fast_backward(g_amp, saved, self._fast)  # (N, S, 1, N)
                    return g_w.view(n, s, n).permute(1, 0, 2).reshape(s, n * n) @ self._basis_folded.T
                g_w = _fast_backward(g_amp, saved, self._fast, per_plane=True)  # (N, S, K, N)
                g_w = g_w.permute(1, 2, 0, 3).reshape(s, k, n * n)
                return g_w.sum(dim=1) @ self._basis_folded.T, g_w @ self._tilt_folded.T

        return amp.view(shape).permute(1, 2, 0, 3), vjp

    def _plane_tilt(self, plane_tilt: torch.Tensor, n_samples: int, n_planes: int) -> torch.Tensor:
        t = torch.as_tensor(plane_tilt, dtype=self.dtype, device=self.device)
        if t.shape != (n_samples, n_planes, 2):
            raise ValueError(f"expected plane_tilt ({n_samples}, {n_planes}, 2), got {tuple(t.shape)}")
        return t

    def _fast_inputs(self, coefficients: torch.Tensor, diversity: torch.Tensor, plane_tilt=None):
        a = self._coefficients(coefficients)
        factor = self._factor(diversity)
        n = self.pupil.n_pixels
        s, k = a.shape[0], factor.shape[0]
        w = (a @ self._basis_folded).view(s, 1, n, n)
        if plane_tilt is not None:
            t = self._plane_tilt(plane_tilt, s, k)
            w = w + (t @ self._tilt_folded).view(s, k, n, n)
        w = w.permute(2, 0, 1, 3)  # (N, S, 1 or K, N)
        h, wd = self.shape
        return w, self.planar_factor(factor), (h, s, k, wd)

    def planar_factor(self, factor: torch.Tensor) -> torch.Tensor:
        """A complex diversity factor (K, N*N) as the fast path's planar (N, 2, 1, K, N), fold order."""
        cached = getattr(self, "_planar_cache", None)
        if cached is not None and cached[0] is factor:
            return cached[1]
        n, k = self.pupil.n_pixels, factor.shape[0]
        o = self._fold_order
        f = factor.view(k, n, n)[:, o][:, :, o]
        planar = torch.stack([f.real, f.imag]).permute(2, 0, 1, 3).unsqueeze(2).contiguous()
        self._planar_cache = (factor, planar)
        return planar

    def _coefficients(self, coefficients: torch.Tensor) -> torch.Tensor:
        a = torch.as_tensor(coefficients, dtype=self.dtype, device=self.device)
        if a.ndim == 1:
            a = a[None]
        if a.ndim != 2 or a.shape[-1] != self.n_modes:
            raise ValueError(f"expected coefficients (S, {self.n_modes}), got {tuple(a.shape)}")
        return a

    def _factor(self, diversity: torch.Tensor) -> torch.Tensor:
        if torch.is_tensor(diversity) and diversity.is_complex():
            return diversity
        return self.diversity_factor(diversity)
