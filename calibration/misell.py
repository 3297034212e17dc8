"""A global first guess by multi-plane Gerchberg-Saxton (Misell) phase retrieval.

Gradient descent on the NCC objective (`lbfgs`) finds the nearest minimum; beyond about
0.3 waves RMS, and at 50 and more modes, that is often not the truth (BENCHMARKS.md).
Misell's iteration (Misell 1973; Gerchberg & Saxton 1972) works on the field instead: for
each diversity plane in turn, propagate the pupil field to the focal plane, keep its phase
and put in the measured amplitude, propagate back, take the plane's diversity off and keep
only the phase on the known pupil amplitude.  It makes no use of a gradient of the
coefficients, so it is not held by the same local minima; it stagnates instead, which is
why its result is a start for L-BFGS and never an answer.

The retrieved phase is wrapped (a strong aberration spans several waves).  Its Noll
coefficients come from the phase *differences* between neighbouring pupil pixels, which
are small and unambiguous where the phase is smooth, fitted by least squares to the modes'
differences: no unwrapping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from aoctl.optics.propagation import Propagator
from aoctl.optics.pupil import Pupil, PupilSpec

DEFOCUS = 3  # coefficient index of Noll j = 4


@dataclass(frozen=True)
class MisellOptions:
    """Iterations (each visits every plane once) and the pupil sampling of the iteration."""

    iterations: int = 100
    pupil_pixels: int = 64  # 64 samples across resolve the protocol's modes up to radial order 13


class PhaseDifferenceFit:
    """Noll coefficients (waves) of a wrapped pupil phase, from neighbouring pixels' phase differences."""

    def __init__(self, pupil: Pupil, n_modes: int) -> None:
        basis = pupil.basis(n_modes)  # (M, N, N)
        m = pupil.mask
        self._pairs_x = m[:, 1:] & m[:, :-1]
        self._pairs_y = m[1:, :] & m[:-1, :]
        dzx = (basis[:, :, 1:] - basis[:, :, :-1])[:, self._pairs_x]
        dzy = (basis[:, 1:, :] - basis[:, :-1, :])[:, self._pairs_y]
        design = np.concatenate([dzx, dzy], axis=1).T[:, 1:]  # piston has no differences
        self._solve = np.linalg.pinv(design)  # (M - 1, pairs)
        self.n_modes = n_modes

    def __call__(self, field: torch.Tensor) -> np.ndarray:
        """(S, N, N) complex pupil fields -> (S, n_modes) coefficients, piston 0."""
        u = field.to(torch.complex128)
        dx = torch.angle(u[:, :, 1:] * u[:, :, :-1].conj()).cpu().numpy()[:, self._pairs_x]
        dy = torch.angle(u[:, 1:, :] * u[:, :-1, :].conj()).cpu().numpy()[:, self._pairs_y]
        waves = np.concatenate([dx, dy], axis=1) / (2 * math.pi)
        c = np.zeros((u.shape[0], self.n_modes))
        c[:, 1:] = waves @ self._solve.T
        return c


class MisellStart:
    """Coefficients (S, n_modes) in waves from normalised amplitudes (S, K, H, W) on K defocus planes."""

    def __init__(
        self,
        n_modes: int,
        shape: tuple[int, int],
        pixel_scale: float,
        options: MisellOptions | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        self.options = options or MisellOptions()
        self.n_modes = n_modes
        n = self.options.pupil_pixels
        self.pupil = Pupil(PupilSpec(n_pixels=n))
        self.device = torch.device(device)
        self.propagator = Propagator(n, shape, pixel_scale, "mft", torch.float32, self.device)
        self._amplitude = torch.as_tensor(self.pupil.amplitude, dtype=torch.float32, device=self.device)
        self._basis = torch.as_tensor(self.pupil.basis(max(n_modes, DEFOCUS + 1)), dtype=torch.float32)
        self._fit = PhaseDifferenceFit(self.pupil, n_modes)

    def _pupil_field(self, coefficients: np.ndarray) -> torch.Tensor:
        c = torch.as_tensor(np.asarray(coefficients, float)[:, : self.n_modes], dtype=torch.float32)
        w = torch.tensordot(c, self._basis[: c.shape[1]], dims=1).to(self.device)
        return torch.polar(self._amplitude.expand_as(w), 2 * math.pi * w)

    @torch.no_grad()
    def __call__(self, amplitudes: np.ndarray, diversity, start: np.ndarray | None = None) -> np.ndarray:
        """Retrieved coefficients, piston, tip and tilt 0; `start` (S, M) seeds the phase (default flat)."""
        a = torch.as_tensor(np.asarray(amplitudes, np.float32), device=self.device)
        if a.ndim != 4:
            raise ValueError(f"amplitudes must be (S, K, H, W), got {tuple(a.shape)}")
        alphas = np.asarray(diversity, float)
        if alphas.shape != (a.shape[1],):
            raise ValueError(f"{a.shape[1]} planes need {a.shape[1]} diversity values, got {alphas.tolist()}")
        s = a.shape[0]
        u = self._pupil_field(np.zeros((s, 1)) if start is None else start)
        defocus = self._basis[DEFOCUS].to(self.device)
        factors = [torch.polar(torch.ones_like(defocus), 2 * math.pi * float(al) * defocus) for al in alphas]
        tiny = torch.finfo(torch.float32).tiny
        for _ in range(self.options.iterations):
            for k, d in enumerate(factors):
                e = self.propagator(u * d)
                e = a[:, k] * e / e.abs().clamp_min(tiny)
                back = self.propagator.adjoint(e) * d.conj()
                u = self._amplitude * back / back.abs().clamp_min(tiny)
        c = self._fit(u)
        c[:, :DEFOCUS] = 0.0
        return c
