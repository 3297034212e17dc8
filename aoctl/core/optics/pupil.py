"""Pupil grids: sampling, aperture (circular, optional central obscuration) and amplitude.

The pupil diameter D spans exactly `n_pixels` pixels, symmetric about the centre.
Arrays are [row, col] = [y, x]; the first row is y = -max.  Coordinates are normalised
to the pupil radius (rho = 1 at the edge).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .zernike import fit_zernike, zernike, zernike_basis

AmplitudeProfile = Literal["uniform", "gaussian", "supergaussian"]


class PupilSpec(BaseModel):
    """What a pupil is: sampling, obscuration and amplitude profile."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    n_pixels: int = Field(128, ge=8, le=4096, description="pixels across the pupil diameter")
    obscuration: float = Field(0.0, ge=0.0, lt=1.0, description="central obscuration, fraction of D")
    amplitude: AmplitudeProfile = "uniform"
    waist: float = Field(1.0, gt=0.0, description="1/e^2 intensity radius, pupil radii")
    order: float = Field(4.0, gt=0.0, description="super-Gaussian exponent of rho/waist")
    antialias: int = Field(4, ge=1, le=16, description="edge supersampling per axis (1: hard edge)")

    @model_validator(mode="after")
    def _check(self) -> PupilSpec:
        if self.amplitude == "gaussian" and self.order != 4.0:
            raise ValueError("'order' applies to the super-Gaussian profile only")
        return self


def coordinates(n_pixels: int) -> np.ndarray:
    """Normalised pixel-centre coordinates of one axis: (2n + 1 - N) / N, from -1 + 1/N to 1 - 1/N.

    The N pixels tile [-1, 1] exactly, so the aperture is never clipped by the grid.
    """
    return (2.0 * np.arange(n_pixels) + 1.0 - n_pixels) / n_pixels


class Pupil:
    """A sampled pupil: amplitude A(y, x) (0 outside), coordinates and a Zernike basis."""

    def __init__(self, spec: PupilSpec | None = None, **kwargs) -> None:
        self.spec = spec if spec is not None else PupilSpec(**kwargs)
        n = self.spec.n_pixels
        c = coordinates(n)
        self.y, self.x = np.meshgrid(c, c, indexing="ij")
        self.rho = np.hypot(self.x, self.y)
        self.aperture = self._aperture_fraction()
        self.mask = self.aperture > 0
        self.amplitude = self.aperture * self._profile(self.rho)

    @property
    def n_pixels(self) -> int:
        return self.spec.n_pixels

    def _inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        r = np.hypot(x, y)
        return (r <= 1.0) & (r >= self.spec.obscuration)

    def _aperture_fraction(self) -> np.ndarray:
        """Fraction of each pixel's area inside the aperture (antialiased edge)."""
        s = self.spec.antialias
        if s == 1:
            return self._inside(self.x, self.y).astype(float)
        step = 2.0 / self.spec.n_pixels
        offsets = (np.arange(s) + 0.5) / s - 0.5
        frac = np.zeros_like(self.x)
        for dy in offsets:
            for dx in offsets:
                frac += self._inside(self.x + dx * step, self.y + dy * step)
        return frac / s**2

    def _profile(self, rho: np.ndarray) -> np.ndarray:
        spec = self.spec
        if spec.amplitude == "uniform":
            return np.ones_like(rho)
        order = 2.0 if spec.amplitude == "gaussian" else spec.order
        # field amplitude of a beam whose intensity falls to 1/e^2 at rho = waist
        return np.exp(-((rho / spec.waist) ** order))

    def zernike(self, j: int) -> np.ndarray:
        """Noll mode j on this grid (zero outside the aperture)."""
        return np.where(self.mask, zernike(j, self.x, self.y), 0.0)

    def basis(self, n_modes: int) -> np.ndarray:
        """Modes 1..n_modes on this grid, shape (n_modes, N, N), zero outside the aperture."""
        return zernike_basis(n_modes, self.x, self.y) * self.mask

    def wavefront(self, coefficients: np.ndarray) -> np.ndarray:
        """Wavefront map in waves, (..., N, N), from Noll coefficients (..., n_modes)."""
        c = np.asarray(coefficients, float)
        return np.tensordot(c, self.basis(c.shape[-1]), axes=(-1, 0))

    def fit(self, wavefront: np.ndarray, n_modes: int) -> np.ndarray:
        """Least-squares Noll coefficients of a wavefront map over the aperture."""
        return fit_zernike(wavefront, self.mask & (self.aperture >= 0.5), n_modes, self.x, self.y)
