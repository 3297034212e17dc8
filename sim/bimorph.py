"""A bimorph deformable mirror: influence functions from a Poisson-type plate model, piezo dynamics.

A voltage V on an electrode bends the plate with a curvature proportional to V over the
electrode's area: the surface w solves  laplacian(w) = -k V(x, y)  over the mirror disc,
w = 0 at its rim (the mount).  The solid electrode of the inner disc covers the whole
mirror, so it makes the overall curvature.  Influence functions are solved once, all
electrodes at once, by conjugate gradients on a square grid, then sampled anywhere by
bilinear interpolation.  Units: mm for positions, micrometres for the surface.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from drivers.mirror import ElectrodeLayout


class PiezoSettings(BaseModel):
    """Optional non-ideal piezo behaviour (both off by default)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    hysteresis_v: float = Field(0.0, ge=0, description="width of the backlash (play) band, volts")
    creep_fraction: float = Field(0.0, ge=0, lt=1, description="share of a step that arrives late")
    creep_tau_s: float = Field(5.0, gt=0, description="time constant of that late share")


class BimorphSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    grid: int = Field(121, ge=31, le=1025, description="solver grid points across the mirror (1 mm)")
    segment_um_per_v: float = Field(
        0.02, gt=0, description="peak surface of a 1 V poke of a central segment, micrometres"
    )
    solid_um_per_v: float = Field(0.01, gt=0, description="peak surface of 1 V on the solid electrode")
    plate: Literal["clamped", "free"] = Field(
        "clamped",
        description="clamped: the surface held at 0 on the rim; free: a free-edge plate on a three-point "
        "mount (the free-space solution, piston and tip/tilt taken out)",
    )
    tilt_share: float = Field(
        1.0,
        ge=0.0,
        le=1.0,
        description="share of each influence function's own tip/tilt (its best plane over the beam) kept: a "
        "mount that leaves the plate little tilt stroke (0.1), so that its coma-like shapes come with the tilt "
        "they cannot shed",
    )
    ring_gains: tuple[float, ...] = Field(
        (), description="strength of each ring's segments relative to the first ring's (empty: all equal)"
    )
    piezo: PiezoSettings = PiezoSettings()


def _laplacian(w: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """-laplacian (grid units) of fields (B, N, N) that vanish outside `inside`."""
    p = np.pad(w * inside, ((0, 0), (1, 1), (1, 1)))
    lap = 4 * p[:, 1:-1, 1:-1] - p[:, :-2, 1:-1] - p[:, 2:, 1:-1] - p[:, 1:-1, :-2] - p[:, 1:-1, 2:]
    return lap * inside


def _dst1(a: np.ndarray) -> np.ndarray:
    """DST-I over the last two axes, by FFT of the odd extension."""
    for axis in (-1, -2):
        n = a.shape[axis]
        z = np.zeros_like(np.take(a, [0], axis=axis))
        ext = np.concatenate([z, a, z, -np.flip(a, axis=axis)], axis=axis)
        a = -np.fft.rfft(ext, axis=axis).imag.take(np.arange(1, n + 1), axis=axis) / 2
    return a


def _square_inverse(r: np.ndarray) -> np.ndarray:
    """Exact inverse of the 5-point -laplacian on the whole square grid (w = 0 beyond it)."""
    n = r.shape[-1]
    k = np.arange(1, n + 1)
    lam = 4 - 2 * np.cos(np.pi * k / (n + 1))[:, None] - 2 * np.cos(np.pi * k / (n + 1))[None, :]
    return _dst1(_dst1(r) / lam) * (2 / (n + 1)) ** 2


def solve_poisson(rhs: np.ndarray, inside: np.ndarray, tol: float = 1e-9, max_iter: int = 500) -> np.ndarray:
    """w with -laplacian(w) = rhs inside, w = 0 outside, for a batch (B, N, N).

    Conjugate gradients preconditioned by the square's exact inverse (by sine transforms),
    which differs from the disc's operator only near the rim: a few tens of iterations.
    """
    b = rhs * inside
    x = np.zeros_like(b)
    r = b.copy()
    z = _square_inverse(r) * inside
    p = z.copy()
    rz = np.einsum("bij,bij->b", r, z)
    stop = tol**2 * np.maximum(np.einsum("bij,bij->b", b, b), 1e-300)
    for _ in range(max_iter):
        ap = _laplacian(p, inside)
        alpha = rz / np.maximum(np.einsum("bij,bij->b", p, ap), 1e-300)
        x += alpha[:, None, None] * p
        r -= alpha[:, None, None] * ap
        if np.all(np.einsum("bij,bij->b", r, r) <= stop):
            break
        z = _square_inverse(r) * inside
        rz_new = np.einsum("bij,bij->b", r, z)
        p = z + (rz_new / np.maximum(rz, 1e-300))[:, None, None] * p
        rz = rz_new
    return x


def solve_free(rhs: np.ndarray, inside: np.ndarray, step: float) -> np.ndarray:
    """w with -laplacian(w) = rhs on the plane (no boundary: the free-space Green's function -log(r) / 2 pi,
    by zero-padded FFT convolution), held on a three-point mount: the plane through three points near
    the rim (at 0.95 of the radius, 120 deg apart) taken out.  rhs (B, N, N) per unit area, `step` the
    grid spacing."""
    b, n, _ = rhs.shape
    m = 2 * n
    k = np.arange(m)
    k = np.minimum(k, m - k) * step
    r = np.hypot(k[:, None], k[None, :])
    green = -np.log(np.where(r > 0, r, step / 2)) / (2 * np.pi)  # the origin: the log's mean over a cell, roughly
    g = np.fft.rfft2(green)
    w = np.fft.irfft2(np.fft.rfft2(rhs * inside, s=(m, m)) * g, s=(m, m))[:, :n, :n] * step**2
    c = (n - 1) / 2
    angles = np.deg2rad([90.0, 210.0, 330.0])
    py = np.round(c + 0.95 * c * np.sin(angles)).astype(int)
    px = np.round(c + 0.95 * c * np.cos(angles)).astype(int)
    basis = np.stack([np.ones(3), px - c, py - c], axis=1).astype(float)
    coef = np.linalg.solve(basis, w[:, py, px].T)  # (3, B): the plane through the mount points
    yy, xx = np.mgrid[0:n, 0:n] - c
    w -= coef[0][:, None, None] + coef[1][:, None, None] * xx + coef[2][:, None, None] * yy
    return w * inside


_solved: dict[str, np.ndarray] = {}  # influence functions by settings, solved once per process


class BimorphMirror:
    """Influence functions (surface per volt) and the piezo's response to applied voltages."""

    def __init__(self, settings: BimorphSettings | None = None, layout: ElectrodeLayout | None = None) -> None:
        self.settings = s = settings or BimorphSettings()
        self.layout = layout or ElectrodeLayout()
        radius = self.layout.mirror_diameter_mm / 2
        self.axis_mm = np.linspace(-radius, radius, s.grid)
        key = s.model_dump_json(exclude={"piezo"}) + self.layout.model_dump_json()
        if key not in _solved:
            _solved[key] = self._solve()
        self.influence_um = _solved[key]
        self._play = np.zeros(self.layout.n_electrodes)
        self._slow = np.zeros(self.layout.n_electrodes)
        self._t_last: float | None = None

    def _solve(self) -> np.ndarray:
        s, layout = self.settings, self.layout
        n = s.grid
        radius = layout.mirror_diameter_mm / 2
        y, x = np.meshgrid(self.axis_mm, self.axis_mm, indexing="ij")
        inside = (np.hypot(x, y) < radius * (1 - 1e-9)).astype(float)
        owner = layout.electrode_map(x, y)
        rhs = np.zeros((layout.n_electrodes, n, n))
        gains = np.ones(layout.n_segmented)
        if s.ring_gains:
            if len(s.ring_gains) != len(layout.rings):
                raise ValueError(f"ring_gains has {len(s.ring_gains)} values for {len(layout.rings)} rings")
            gains = np.repeat(np.asarray(s.ring_gains, float), [r.count for r in layout.rings])
        for i in range(layout.n_segmented):
            rhs[i] = owner == i
        rhs[layout.n_segmented :] = 1.0
        if s.plate == "free":
            w = solve_free(rhs, inside, self.axis_mm[1] - self.axis_mm[0])
        else:
            w = solve_poisson(rhs, inside)
        # scale: a 1 V poke of the first (central) segment peaks at segment_um_per_v
        ref = np.abs(w[0]).max() if layout.n_segmented else 1.0
        scale = np.full(layout.n_electrodes, s.segment_um_per_v / ref)
        scale[: layout.n_segmented] *= gains
        for k in range(layout.n_segmented, layout.n_electrodes):
            scale[k] = s.solid_um_per_v / np.abs(w[k]).max()
        w = w * scale[:, None, None] * inside  # (E, N, N) micrometres per volt
        if s.tilt_share < 1.0:  # take (1 - share) of each function's best plane over the beam out
            disc = np.hypot(x, y) < layout.aperture_diameter_mm / 2
            basis = np.stack([x[disc], y[disc]], axis=1)
            tilt = np.linalg.lstsq(np.column_stack([np.ones(disc.sum()), basis]), w[:, disc].T, rcond=None)[0][1:]
            w -= (1.0 - s.tilt_share) * (tilt[0][:, None, None] * x + tilt[1][:, None, None] * y) * inside
        return w

    @property
    def n_electrodes(self) -> int:
        return self.layout.n_electrodes

    def sample(self, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
        """Influence functions at points (x, y) in mm: (E, *x.shape), bilinear, 0 off the mirror."""
        a = self.axis_mm
        step = a[1] - a[0]
        fx = np.clip((np.asarray(x_mm) - a[0]) / step, 0, len(a) - 1 - 1e-9)
        fy = np.clip((np.asarray(y_mm) - a[0]) / step, 0, len(a) - 1 - 1e-9)
        ix, iy = fx.astype(int), fy.astype(int)
        tx, ty = fx - ix, fy - iy
        f = self.influence_um
        out = (
            f[:, iy, ix] * (1 - tx) * (1 - ty)
            + f[:, iy, ix + 1] * tx * (1 - ty)
            + f[:, iy + 1, ix] * (1 - tx) * ty
            + f[:, iy + 1, ix + 1] * tx * ty
        )
        off = np.hypot(x_mm, y_mm) > self.layout.mirror_diameter_mm / 2
        out[:, off] = 0.0
        return out

    def effective_volts(self, applied: np.ndarray, t_s: float) -> np.ndarray:
        """Voltages the plate responds to at time t_s after hysteresis (play) and creep."""
        p = self.settings.piezo
        v = np.asarray(applied, float)
        if p.hysteresis_v > 0:
            half = p.hysteresis_v / 2
            self._play = np.clip(self._play, v - half, v + half)
            v = self._play.copy()
        if p.creep_fraction > 0:
            dt = 0.0 if self._t_last is None else max(0.0, t_s - self._t_last)
            self._slow += (v - self._slow) * (1 - math.exp(-dt / p.creep_tau_s))
            v = (1 - p.creep_fraction) * v + p.creep_fraction * self._slow
        self._t_last = t_s
        return v
