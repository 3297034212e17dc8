"""Shack-Hartmann processing: subapertures, centroids, slopes, and wavefront reconstruction.

Geometry: subaperture centres (pixel coordinates, continuous, pixel (0, 0) spanning
[0, 1) x [0, 1)) of a square lenslet grid, from [wfs] (drivers.wfs_geometry).
Centroids: a thresholded centre of gravity in a square window around each reference spot,
vectorised over all subapertures.  A subaperture is valid when its flux is above a floor
and no pixel of its window is saturated; invalid ones are reported, never crash the loop.
Slopes are spot displacements from the reference positions, in pixels; the wavefront
reconstruction (modal, least squares on the Noll Zernike derivatives) turns them into
waves over the beam, whose radius is 1 in pupil coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from aoctl.core.optics.zernike import zernike_basis, zernike_derivatives
from drivers.wfs_geometry import WfsGeometry


@dataclass(frozen=True)
class Subapertures:
    """Reference spot positions (S, 2) as (row, col) pixels, and their pupil coordinates (S, 2) as (y, x)."""

    reference_px: np.ndarray
    pupil_yx: np.ndarray

    @property
    def count(self) -> int:
        return len(self.reference_px)


def grid_subapertures(
    geometry: WfsGeometry, sensor_shape: tuple[int, int], centre_px=None, lenslet_px=None
) -> Subapertures:
    """Subapertures of a square lenslet grid on the beam: every lenslet that the beam touches (dark ones
    are flagged invalid when measured).

    The beam centre `centre_px` (row, col) defaults to the sensor centre; the lattice passes through
    `lenslet_px` (a lenslet centre, e.g. wfs_pupil.find_pupil's), by default so that the beam centre falls on
    a lenslet corner.
    """
    p = geometry.pitch_px
    centre = np.array(centre_px if centre_px is not None else (sensor_shape[0] / 2, sensor_shape[1] / 2), float)
    radius_px = geometry.beam_radius_px
    if lenslet_px is None:
        origin = centre + p / 2  # a lenslet centre half a pitch from a corner at the beam centre
    else:
        origin = np.asarray(lenslet_px, float)
    first = origin + np.round((centre - radius_px - p - origin) / p) * p  # lattice points from below the beam
    n = int(np.ceil(2 * (radius_px + p) / p)) + 1
    k = np.arange(n) * p
    ly, lx = np.meshgrid(first[0] + k, first[1] + k, indexing="ij")
    dy, dx = ly - centre[0], lx - centre[1]
    near = np.hypot(np.maximum(np.abs(dy) - p / 2, 0), np.maximum(np.abs(dx) - p / 2, 0))
    keep = near < radius_px
    ref = np.stack([ly[keep], lx[keep]], axis=1)
    return Subapertures(ref, (ref - centre) / radius_px)


@dataclass(frozen=True)
class Measurement:
    """One frame: spot positions (S, 2) px, flux (S,), validity (S,), slopes (S, 2) px vs the reference."""

    spots_px: np.ndarray
    flux: np.ndarray
    valid: np.ndarray
    slopes_px: np.ndarray

    def stacked(self) -> tuple[np.ndarray, np.ndarray]:
        """Slopes (2S,) as (all row slopes, then all column slopes) and their validity (2S,)."""
        return np.concatenate([self.slopes_px[:, 0], self.slopes_px[:, 1]]), np.concatenate([self.valid, self.valid])


class ShackHartmann:
    """Centroids and slopes of frames, vectorised over subapertures."""

    def __init__(self, subapertures: Subapertures, geometry: WfsGeometry, saturation: float | None = None) -> None:
        self.sub, self.geometry, self.saturation = subapertures, geometry, saturation
        w = geometry.window_px
        first = np.floor(subapertures.reference_px - w / 2 + 0.5).astype(int)  # window's first row/col
        self._rows = first[:, 0, None] + np.arange(w)[None, :]  # (S, w)
        self._cols = first[:, 1, None] + np.arange(w)[None, :]
        self._index: tuple | None = None
        self._first = first.astype(np.float64)  # (S, 2) window origin, px
        # one matrix product gives each window's flux and first moments: columns 1, row + 0.5, col + 0.5
        i, j = np.divmod(np.arange(w * w), w)
        self._moments = np.stack([np.ones(w * w), i + 0.5, j + 0.5], axis=1).astype(np.float32)

    def windows(self, frame: np.ndarray) -> np.ndarray:
        """(S, w, w) pixel windows; windows reaching outside the frame are clipped to its edge."""
        if self._index is None or self._index[0] != frame.shape:
            h, w = frame.shape
            rows = np.clip(self._rows, 0, h - 1)
            cols = np.clip(self._cols, 0, w - 1)
            self._index = (frame.shape, rows[:, :, None] * w + cols[:, None, :])
        return np.take(frame.reshape(-1), self._index[1])

    def measure(self, frame: np.ndarray) -> Measurement:
        raw = self.windows(np.asarray(frame))
        win = raw.astype(np.float32)
        flat = win.reshape(len(win), -1)
        peak = flat.max(axis=1)
        flat -= (self.geometry.threshold * peak)[:, None]
        np.maximum(flat, 0, out=flat)
        moments = (flat @ self._moments).astype(np.float64)  # (S, 3)
        flux = moments[:, 0]
        safe = np.where(flux > 0, flux, 1.0)
        spots = self._first + moments[:, 1:] / safe[:, None]
        med = float(np.median(flux))
        valid = flux > self.geometry.min_flux_fraction * max(med, 1e-12)
        if self.saturation is not None:
            valid &= peak < self.saturation
        slopes = np.where(valid[:, None], spots - self.sub.reference_px, 0.0)
        return Measurement(spots, flux, valid, slopes)


class ModalReconstructor:
    """Slopes (px) <-> Noll coefficients (waves), least squares on the Zernike derivatives."""

    def __init__(self, subapertures: Subapertures, geometry: WfsGeometry, n_modes: int) -> None:
        y, x = subapertures.pupil_yx[:, 0], subapertures.pupil_yx[:, 1]
        dx = np.stack([zernike_derivatives(j, x, y)[0] for j in range(1, n_modes + 1)], axis=1)
        dy = np.stack([zernike_derivatives(j, x, y)[1] for j in range(1, n_modes + 1)], axis=1)
        # slope in px of each spot per wave of each mode: rows (S y-slopes, then S x-slopes)
        self.slopes_per_wave = np.concatenate([dy, dx]) / geometry.waves_per_px_slope  # (2S, N)
        self.slopes_per_wave[:, 0] = 0.0  # piston makes no slope
        self.n_modes = n_modes
        self.sub, self.geometry = subapertures, geometry
        self._pinv: tuple[bytes, np.ndarray] | None = None

    def slopes(self, coefficients: np.ndarray) -> np.ndarray:
        """Spot displacements (S, 2) (row, col) px that the wavefront `coefficients` makes."""
        s = self.slopes_per_wave @ np.asarray(coefficients, float)
        return np.stack(np.split(s, 2), axis=1)

    def coefficients(self, m: Measurement) -> np.ndarray:
        """Noll coefficients (waves) fitted to the valid slopes; piston reported as 0."""
        return self.fit(*m.stacked())

    def fit(self, s: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Noll coefficients of stacked slopes s (2S,) = (y-slopes, x-slopes) where v (2S,) is true."""
        c = np.zeros(self.n_modes)
        if v.sum() < self.n_modes - 1:
            return c
        key = np.packbits(v).tobytes()
        if self._pinv is None or self._pinv[0] != key:  # the valid set rarely changes: cache its inverse
            self._pinv = (key, np.linalg.pinv(self.slopes_per_wave[v][:, 1:]))
        c[1:] = self._pinv[1] @ s[v]
        return c


def modes_to_map(coefficients: np.ndarray, n_pixels: int = 64) -> np.ndarray:
    """A wavefront map (n, n) in waves from Noll coefficients, NaN outside the pupil (for reports)."""
    c = np.asarray(coefficients, float)
    w = np.tensordot(c, _map_basis(len(c), n_pixels), 1)
    w[~_map_pupil(n_pixels)] = np.nan
    return w


@cache
def _map_basis(n_modes: int, n_pixels: int) -> np.ndarray:
    """Noll 1..n_modes on an n x n grid over the unit square (row along +y), computed once per size."""
    c = (2 * np.arange(n_pixels) + 1 - n_pixels) / n_pixels
    y, x = np.meshgrid(c, c, indexing="ij")
    basis = zernike_basis(n_modes, x, y)
    basis.flags.writeable = False
    return basis


@cache
def _map_pupil(n_pixels: int) -> np.ndarray:
    c = (2 * np.arange(n_pixels) + 1 - n_pixels) / n_pixels
    y, x = np.meshgrid(c, c, indexing="ij")
    return np.hypot(x, y) <= 1
