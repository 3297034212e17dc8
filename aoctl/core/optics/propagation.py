"""Pupil -> focal plane propagation (Fraunhofer), batched and differentiable in torch.

Convention (docs/conventions.md): E = fftshift(fft2(pad(U))) with numpy's forward sign
exp(-2 pi i f x).  The focal grid has `shape` = (H, W) pixels of `pixel_scale`
lambda F/D; the optical axis falls on pixel (H // 2, W // 2).  Positive wavefront
slope along +x moves light towards larger column index.

Two paths give the same complex field:
- "mft": matrix Fourier transform E = Ly @ U @ Lx^T straight to (H, W); any pixel scale.
- "fft": zero-padded FFT of size N / pixel_scale, then a crop; needs that to be an integer.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import torch

from .pupil import coordinates

Method = Literal["mft", "fft"]

_COMPLEX = {torch.float32: torch.complex64, torch.float64: torch.complex128}


def complex_dtype(dtype: torch.dtype) -> torch.dtype:
    if dtype not in _COMPLEX:
        raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    return _COMPLEX[dtype]


def focal_coordinates(size: int, pixel_scale: float) -> np.ndarray:
    """Focal pixel coordinates of one axis in lambda F/D; pixel size // 2 is the axis."""
    return (np.arange(size) - size // 2) * float(pixel_scale)


def _dft_matrix(n_pupil: int, size: int, pixel_scale: float) -> np.ndarray:
    """(size, n_pupil) matrix exp(-2 pi i u_k y_n), u in lambda F/D, y in units of D."""
    y = coordinates(n_pupil) / 2.0
    u = focal_coordinates(size, pixel_scale)
    return np.exp(-2j * np.pi * np.outer(u, y))


class Propagator:
    """Complex pupil field (..., N, N) -> complex focal field (..., H, W)."""

    def __init__(
        self,
        n_pupil: int,
        shape: tuple[int, int] = (128, 128),
        pixel_scale: float = 0.25,
        method: Method = "mft",
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
    ) -> None:
        if not pixel_scale > 0 or not math.isfinite(pixel_scale):
            raise ValueError(f"pixel_scale must be a positive number of lambda F/D, got {pixel_scale}")
        h, w = (int(s) for s in shape)
        if h < 1 or w < 1:
            raise ValueError(f"focal shape must be positive, got {shape}")
        self.n_pupil, self.shape, self.pixel_scale = int(n_pupil), (h, w), float(pixel_scale)
        self.method, self.dtype = method, dtype
        self.device = torch.device(device)
        self.cdtype = complex_dtype(dtype)
        if method == "mft":
            self._ly = self._tensor(_dft_matrix(self.n_pupil, h, pixel_scale))
            self._lxt = self._tensor(_dft_matrix(self.n_pupil, w, pixel_scale).T.copy())
        elif method == "fft":
            self._setup_fft()
        else:
            raise ValueError(f"method must be 'mft' or 'fft', got {method!r}")

    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, dtype=self.cdtype, device=self.device)

    def _setup_fft(self) -> None:
        n, (h, w) = self.n_pupil, self.shape
        pad = n / self.pixel_scale
        if abs(pad - round(pad)) > 1e-9:
            raise ValueError(
                f"the FFT path needs n_pupil / pixel_scale to be an integer "
                f"({n} / {self.pixel_scale} = {pad:g}); use method='mft'"
            )
        self._pad = int(round(pad))
        if self._pad < max(h, w, n):
            raise ValueError(f"FFT size {self._pad} is smaller than the output {self.shape}")
        # Pupil pixel n goes to array index (n - N//2) mod P (centre at 0), so the result
        # differs from the MFT's symmetric grid only by a half-pixel ramp for even N.
        idx = (np.arange(n) - n // 2) % self._pad
        self._idx = torch.as_tensor(idx, device=self.device)
        delta = n // 2 - (n - 1) / 2.0
        ry = np.exp(-2j * np.pi * focal_coordinates(h, self.pixel_scale) * delta / n)
        rx = np.exp(-2j * np.pi * focal_coordinates(w, self.pixel_scale) * delta / n)
        self._ramp = self._tensor(np.outer(ry, rx))

    def _mft(self, u: torch.Tensor) -> torch.Tensor:
        return self._ly @ u @ self._lxt

    def adjoint(self, focal_field: torch.Tensor) -> torch.Tensor:
        """The MFT's adjoint: complex focal field (..., H, W) -> pupil field (..., N, N).

        Not an inverse: the focal grid sees only its field of view, so what comes back is
        the pupil field low-passed to that view (and scaled).  Used by iterative phase
        retrieval, which keeps only its phase.
        """
        if self.method != "mft":
            raise ValueError("the adjoint propagation exists for method='mft' only")
        if focal_field.shape[-2:] != self.shape:
            raise ValueError(f"focal field is {tuple(focal_field.shape[-2:])}, propagator has {self.shape}")
        return self._ly.conj().transpose(0, 1) @ focal_field.to(self.cdtype) @ self._lxt.conj().transpose(0, 1)

    def __call__(self, pupil_field: torch.Tensor) -> torch.Tensor:
        if pupil_field.shape[-2:] != (self.n_pupil, self.n_pupil):
            raise ValueError(
                f"pupil field is {tuple(pupil_field.shape[-2:])}, propagator expects {self.n_pupil} x {self.n_pupil}"
            )
        u = pupil_field.to(self.cdtype)
        if self.method == "mft":
            return self._mft(u)
        p, (h, w) = self._pad, self.shape
        big = u.new_zeros(u.shape[:-2] + (p, p))
        big[..., self._idx[:, None], self._idx[None, :]] = u
        e = torch.fft.fftshift(torch.fft.fft2(big), dim=(-2, -1))
        r0, c0 = p // 2 - h // 2, p // 2 - w // 2
        return e[..., r0 : r0 + h, c0 : c0 + w] * self._ramp


def fold_order(n: int) -> np.ndarray:
    """Index order [0 .. N/2-1, N-1 .. N/2]: pixel n and its mirror N-1-n sit N/2 apart."""
    h = n // 2
    return np.concatenate([np.arange(h), np.arange(n - 1, h - 1, -1)])


def _fold(x: torch.Tensor, dim: int, out: torch.Tensor) -> torch.Tensor:
    """Write [top + bottom, swap(top - bottom)] of planar x along `dim` (folded order) into out.

    With x = (re, im) on axis 1 and top/bottom the two halves of `dim`, the second half of
    out holds (im_top - im_bot, re_bot - re_top): the sine part with its sign and the
    re/im swap of -i S folded in, so one real GEMM against [C | S] finishes the transform.
    """
    h = x.shape[dim] // 2
    top, bot = x.narrow(dim, 0, h), x.narrow(dim, h, h)
    o = out.narrow(dim, h, h)
    torch.add(top, bot, out=out.narrow(dim, 0, h))
    torch.sub(top[:, 1], bot[:, 1], out=o[:, 0])
    torch.sub(bot[:, 0], top[:, 0], out=o[:, 1])
    return out


def _unfold(g: torch.Tensor, dim: int, out: torch.Tensor) -> torch.Tensor:
    """The transpose of `_fold`."""
    h = g.shape[dim] // 2
    a, b = g.narrow(dim, 0, h), g.narrow(dim, h, h)
    top, bot = out.narrow(dim, 0, h), out.narrow(dim, h, h)
    torch.sub(a[:, 0], b[:, 1], out=top[:, 0])
    torch.add(a[:, 1], b[:, 0], out=top[:, 1])
    torch.add(a[:, 0], b[:, 1], out=bot[:, 0])
    torch.sub(a[:, 1], b[:, 0], out=bot[:, 1])
    return out


class SymmetricMft:
    """The MFT in real (planar) arithmetic, folded on the pupil's symmetric grid.

    With y_{N-1-n} = -y_n, Ly = C - iS has C even and S odd in n, so
    Ly @ u = C_h (u_n + u_{N-1-n}) - i S_h (u_n - u_{N-1-n}) over half the pixels: half
    the multiply-adds of a complex product.  Pupil fields are planar (N, 2, B, N)
    [y, re/im, batch, x] with both pixel axes in `fold_order`; focal fields are
    (H, 2, B, W).  Each stage is one fold and one large real GEMM.  `adjoint` is the
    exact transpose, for hand-written gradients.
    """

    def __init__(
        self, n_pupil: int, shape: tuple[int, int], pixel_scale: float, dtype: torch.dtype, device: torch.device
    ) -> None:
        if n_pupil % 2:
            raise ValueError("the symmetric MFT needs an even pupil sampling")
        self.n, self.shape = n_pupil, shape
        y = coordinates(n_pupil)[: n_pupil // 2] / 2.0

        def cos_sin(size: int) -> torch.Tensor:
            ang = 2 * np.pi * np.outer(focal_coordinates(size, pixel_scale), y)
            return torch.as_tensor(np.hstack([np.cos(ang), np.sin(ang)]), dtype=dtype, device=device)

        self.m_rows = cos_sin(shape[0])  # (H, N) = [C | S]
        self.m_cols_t = cos_sin(shape[1]).T.contiguous()  # (N, W)
        self.m_rows_t = self.m_rows.T.contiguous()
        self.m_cols = self.m_cols_t.T.contiguous()

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        """Pupil (N, 2, B, N), folded order -> focal (H, 2, B, W)."""
        n, b = self.n, u.shape[2]
        hy = self.shape[0]
        t = (self.m_rows @ _fold(u, 0, torch.empty_like(u)).view(n, -1)).view(hy, 2, b, n)
        return _fold(t, 3, torch.empty_like(t)) @ self.m_cols_t

    def adjoint(self, g: torch.Tensor) -> torch.Tensor:
        """Focal (H, 2, B, W) -> pupil (N, 2, B, N), folded order: the transpose of `forward`."""
        n, b = self.n, g.shape[2]
        gt = g @ self.m_cols  # (H, 2, B, N)
        t = _unfold(gt, 3, torch.empty_like(gt))
        gu = (self.m_rows_t @ t.view(self.shape[0], -1)).view(n, 2, b, n)
        return _unfold(gu, 0, torch.empty_like(gu))
