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

from aoctl.core.cancel import raise_if_cancelled
from aoctl.core.optics.propagation import Propagator
from aoctl.core.optics.pupil import Pupil, PupilSpec

DEFOCUS = 3  # coefficient index of Noll j = 4


@dataclass(frozen=True)
class MisellOptions:
    """Iterations (each visits every plane once) and the pupil sampling of the iteration."""

    iterations: int = 100
    pupil_pixels: int = 64  # 64 samples across resolve the protocol's modes up to radial order 13
    fit_rounds: int = 8  # rounds of the phase-difference fit (PhaseDifferenceFit)
    # share of the model's field outside the camera frame kept at each plane's projection
    # (0: the frame's light alone goes back); see MisellStart
    outside_kept: float = 0.6

    def __post_init__(self) -> None:
        if not 0.0 <= self.outside_kept <= 1.0:
            raise ValueError(f"outside_kept is a share of the field, 0 to 1, got {self.outside_kept}")


class PhaseDifferenceFit:
    """Noll coefficients (waves) of a wrapped pupil phase, from neighbouring pixels' phase differences.

    Near the rim a strong high-order aberration changes by more than half a wave between
    neighbours, where a difference wraps.  So the fit is repeated `rounds` times on the
    field with the last fit's phase taken off, whose differences are smaller.  Of 16
    protocol 50-mode aberrations fitted from their exact field, 13 are off (by up to 0.45
    waves) after one round at 64 samples across and 6 after eight; at 128 samples, 8 and 1.
    Where the phase changes by half a wave per sample, the light leaves the sampling's
    field of view (N/2 lambda/D for N samples), far outside the camera's: the data do not
    fix the phase there either.
    """

    def __init__(self, pupil: Pupil, n_modes: int, rounds: int = 1) -> None:
        if rounds < 1:
            raise ValueError(f"the fit needs at least one round, got {rounds}")
        basis = pupil.basis(n_modes)  # (M, N, N)
        self.rounds = rounds
        self._basis = torch.as_tensor(basis, dtype=torch.float64)
        m = pupil.mask
        self._pairs_x = m[:, 1:] & m[:, :-1]
        self._pairs_y = m[1:, :] & m[:-1, :]
        dzx = (basis[:, :, 1:] - basis[:, :, :-1])[:, self._pairs_x]
        dzy = (basis[:, 1:, :] - basis[:, :-1, :])[:, self._pairs_y]
        design = np.concatenate([dzx, dzy], axis=1).T[:, 1:]  # piston has no differences
        self._solve = np.linalg.pinv(design)  # (M - 1, pairs)
        self.n_modes = n_modes

    def _once(self, u: torch.Tensor) -> np.ndarray:
        dx = torch.angle(u[:, :, 1:] * u[:, :, :-1].conj()).cpu().numpy()[:, self._pairs_x]
        dy = torch.angle(u[:, 1:, :] * u[:, :-1, :].conj()).cpu().numpy()[:, self._pairs_y]
        waves = np.concatenate([dx, dy], axis=1) / (2 * math.pi)
        c = np.zeros((u.shape[0], self.n_modes))
        c[:, 1:] = waves @ self._solve.T
        return c

    def __call__(self, field: torch.Tensor) -> np.ndarray:
        """(S, N, N) complex pupil fields -> (S, n_modes) coefficients, piston 0."""
        u = field.to(torch.complex128).cpu()
        c = self._once(u)
        for _ in range(self.rounds - 1):
            phase = torch.tensordot(torch.as_tensor(c), self._basis, dims=1)
            c += self._once(u * torch.polar(torch.ones_like(phase), -2 * math.pi * phase))
        return c


class MisellStart:
    """Coefficients (S, n_modes) in waves from normalised amplitudes (S, K, H, W) on K defocus planes.

    A strong aberration sends part of its light outside the camera frame (13-40 % for the
    protocol's 100-mode inputs that fail).  The focal field is computed on the whole band the
    pupil sampling holds (`pupil_pixels` / pixel_scale pixels across, the frame in its
    centre); the projection puts the measured amplitude inside the frame, scaled to the
    model's light there, and keeps `outside_kept` of the model's field outside, where nothing
    was measured.  With the outside dropped (0) the truth is no fixed point: started at the
    truth of 16 protocol 100-mode inputs, 128 samples across (where the fit of the exact
    field is at most 0.17 waves off), 20 iterations ended 0.01-0.45 waves from it.
    """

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
        h, w = (int(v) for v in shape)
        band = int(round(n / pixel_scale)) if self.options.outside_kept > 0 else 0
        grid = (max(h, band), max(w, band))
        # the frame's axis pixel (size // 2) on the grid's axis pixel, as focal_coordinates puts them
        self._frame = tuple(slice(g // 2 - f // 2, g // 2 - f // 2 + f) for g, f in zip(grid, (h, w), strict=True))
        self.propagator = Propagator(n, grid, pixel_scale, "mft", torch.float32, self.device)
        self._amplitude = torch.as_tensor(self.pupil.amplitude, dtype=torch.float32, device=self.device)
        self._basis = torch.as_tensor(self.pupil.basis(max(n_modes, DEFOCUS + 1)), dtype=torch.float32)
        self._fit = PhaseDifferenceFit(self.pupil, n_modes, self.options.fit_rounds)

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
        kept, rows, cols = self.options.outside_kept, *self._frame
        for _ in range(self.options.iterations):
            raise_if_cancelled()
            for k, d in enumerate(factors):
                e = self.propagator(u * d)
                inside = e[:, rows, cols]
                magnitude = inside.abs()
                ak = a[:, k]
                scale = (magnitude * ak).sum((-2, -1), keepdim=True) / (ak * ak).sum((-2, -1), keepdim=True).clamp_min(
                    tiny
                )
                e = e * kept
                e[:, rows, cols] = scale * ak * inside / magnitude.clamp_min(tiny)
                back = self.propagator.adjoint(e) * d.conj()
                u = self._amplitude * back / back.abs().clamp_min(tiny)
        c = self._fit(u)
        c[:, :DEFOCUS] = 0.0
        return c
