"""The paper's objective f(a) = -sum_k NCCmax(model_k(a), image_k) (Rodimkov et al. sec. 3.4), batched in torch.

NCCmax is the maximum over circular shifts of the normalised cross-correlation, found by
FFT.  With `shared_shift` the planes are matched at one common shift (they come from one
camera, so the spot moves with the beam): the maximum is taken of the sum over planes.

The objective holds the data of D samples; each row of a batch of coefficients is
compared with the sample `rows[i]` (several rows may share a sample: several starts).
The gradient of a maximum is the gradient at the maximising shift, so the correlation
maps are computed without autograd and only the correlation at that shift is
differentiated: same value, same gradient, no FFT in the backward pass.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from aoctl.core.optics.imaging import PhaseDiversityModel


def sample_rows(rows: Sequence[int] | None, count: int, n_samples: int) -> list[int]:
    """The data sample compared with each of `count` coefficient rows; None: one sample for
    all rows, or one sample per row."""
    if rows is None:
        if n_samples not in (1, count):
            raise ValueError(f"{count} coefficient rows for {n_samples} samples: say which rows")
        return [0] * count if n_samples == 1 else list(range(count))
    rows = [int(r) for r in rows]
    if len(rows) != count or min(rows) < 0 or max(rows) >= n_samples:
        raise ValueError(f"rows must give one sample index in [0, {n_samples}) per coefficient row")
    return rows


def standardise(images: torch.Tensor) -> torch.Tensor:
    """(x - mean) / std over the last two axes (population std)."""
    centred = images - images.mean(dim=(-2, -1), keepdim=True)
    std = torch.sqrt((centred**2).mean(dim=(-2, -1), keepdim=True))
    return centred / std.clamp_min(torch.finfo(images.dtype).tiny)


class NCCObjective:
    """f(a) against measured field amplitudes (K, H, W) or (D, K, H, W) on the given planes."""

    def __init__(
        self,
        model: PhaseDiversityModel,
        amplitudes: torch.Tensor,
        diversity: Sequence[float] | torch.Tensor,
        shared_shift: bool = True,
    ) -> None:
        t = torch.as_tensor(amplitudes, dtype=model.dtype, device=model.device)
        if t.ndim == 3:
            t = t[None]
        if t.ndim != 4 or tuple(t.shape[-2:]) != model.shape:
            raise ValueError(
                f"amplitudes must be (K, {model.shape[0]}, {model.shape[1]}) or (D, K, ...), got {tuple(t.shape)}"
            )
        self.model, self.shared_shift = model, shared_shift
        self.factor = model.diversity_factor(diversity)
        if self.factor.shape[0] != t.shape[1]:
            raise ValueError(f"{self.factor.shape[0]} diversities for {t.shape[1]} planes")
        truth = standardise(t)
        self._truth_spectrum = torch.conj(torch.fft.rfft2(truth))
        # tiled 2 x 2, so every circular shift of the data is a view (no copy per evaluation)
        self._tiled = truth.repeat(1, 1, 2, 2)

    @property
    def n_samples(self) -> int:
        return self._tiled.shape[0]

    @property
    def n_planes(self) -> int:
        return self._tiled.shape[1]

    def _rows(self, rows: Sequence[int] | None, count: int) -> list[int]:
        return sample_rows(rows, count, self.n_samples)

    def best_shifts(self, amplitudes: torch.Tensor, sigma: torch.Tensor, rows: list[int]) -> list[list[tuple]]:
        """Circular shift (rows, cols) maximising the NCC, per batch row and plane."""
        h, w = self.model.shape
        with torch.no_grad():
            # c[s] = sum_x P[x + s] T[x]: the correlation of every circular shift, by FFT
            truth = self._truth_spectrum[0] if self.n_samples == 1 else self._truth_spectrum[rows]
            spectra = torch.fft.rfft2(amplitudes) * truth
            if self.shared_shift:
                # the sum over planes of NCC_k = c_k / (n sigma_k) is linear: one inverse FFT
                total = torch.fft.irfft2((spectra / sigma[..., None, None]).sum(dim=1), s=(h, w))
                best = total.flatten(1).argmax(dim=1)[:, None].expand(-1, self.n_planes)
            else:
                # sigma_k > 0 does not move a plane's maximum
                best = torch.fft.irfft2(spectra, s=(h, w)).flatten(2).argmax(dim=2)
        return [[divmod(i, w) for i in row] for row in best.tolist()]

    def _terms(self, amplitudes: torch.Tensor, rows: list[int]):
        """mu_P, sigma_P (S, K), the data at each plane's best shift (S, K, H, W), and NCC (S, K)."""
        h, w = self.model.shape
        n = h * w
        s1 = amplitudes.sum(dim=(-2, -1))
        s2 = (amplitudes * amplitudes).sum(dim=(-2, -1))
        sigma = torch.sqrt((s2 / n - (s1 / n) ** 2).clamp_min(torch.finfo(amplitudes.dtype).tiny))
        shifts = self.best_shifts(amplitudes.detach(), sigma.detach(), rows)
        # roll by s = the tiled data viewed at (H - r, W - c); same memory layout as the model's
        # amplitudes, so everything downstream (and the gradient) keeps it without copies
        rolled = torch.empty_like(amplitudes)
        for i, (sample, row) in enumerate(zip(rows, shifts, strict=True)):
            if self.shared_shift:  # one shift for every plane: one view, one copy
                r, c = row[0]
                rolled[i].copy_(self._tiled[sample, :, h - r : 2 * h - r, w - c : 2 * w - c])
                continue
            for k, (r, c) in enumerate(row):
                rolled[i, k].copy_(self._tiled[sample, k, h - r : 2 * h - r, w - c : 2 * w - c])
        # the data are zero-mean, so sum(P~ T~) = sum(P T~) / sigma_P
        return s1 / n, sigma, rolled, (amplitudes * rolled).sum(dim=(-2, -1)) / (n * sigma)

    def ncc(self, amplitudes: torch.Tensor, rows: Sequence[int] | None = None) -> torch.Tensor:
        """NCC at the best shift, (S, K), of model amplitudes (S, K, H, W) against the data."""
        return self._terms(amplitudes, self._rows(rows, amplitudes.shape[0]))[3]

    def __call__(
        self, coefficients: torch.Tensor, rows: Sequence[int] | None = None, plane_tilt: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Objective per row, (S,), for coefficients (S, n_modes); minimum -K at a perfect match (autograd)."""
        if plane_tilt is None:
            amplitudes = self.model.amplitude(coefficients, self.factor)
        else:
            amplitudes = self.model.focal_field(coefficients, self.factor, plane_tilt).abs()
        return -self.ncc(amplitudes, rows).sum(dim=1)

    def value_and_grad(
        self, coefficients: torch.Tensor, rows: Sequence[int] | None = None, plane_tilt: torch.Tensor | None = None
    ):
        """f (S,) and df/da (S, n_modes), computed directly (no autograd graph).

        With `plane_tilt` (S, K, 2), each plane's own sub-pixel pointing (waves of Z_2, Z_3):
        f, df/da and df/dt (S, K, 2).
        With f_k = sum(P T) / (n sigma): df_k/dP = T / (n sigma) - f_k (P - mu) / (n sigma^2).
        """
        amplitudes, vjp = self.model.amplitude_vjp(coefficients, self.factor, plane_tilt)
        with torch.no_grad():
            mu, sigma, rolled, f = self._terms(amplitudes, self._rows(rows, amplitudes.shape[0]))
            n = amplitudes.shape[-2] * amplitudes.shape[-1]
            # d(-sum_k f_k)/dP = c1 P - c1 mu - T / (n sigma), c1 = f / (n sigma^2)
            c1 = (f / (n * sigma * sigma))[..., None, None]
            grad_p = amplitudes * c1
            grad_p.sub_(c1 * mu[..., None, None])
            grad_p.addcmul_(rolled, (-1.0 / (n * sigma))[..., None, None])
        grads = vjp(grad_p)
        return (-f.sum(dim=1), grads) if plane_tilt is None else (-f.sum(dim=1), *grads)
