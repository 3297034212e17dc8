"""Shack-Hartmann processing: subapertures, centroids, slopes, and wavefront reconstruction.

Geometry: subaperture centres (pixel coordinates, continuous, pixel (0, 0) spanning
[0, 1) x [0, 1)) of a square lenslet grid, from config or found from a reference frame.
Centroids: a thresholded centre of gravity in a square window around each reference spot,
vectorised over all subapertures.  A subaperture is valid when its flux is above a floor
and no pixel of its window is saturated; invalid ones are reported, never crash the loop.
Slopes are spot displacements from the reference positions, in pixels; the wavefront
reconstruction (modal on Noll Zernike derivatives, or zonal, Southwell) turns them into
waves over the beam, whose radius is 1 in pupil coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from aoctl.optics.zernike import zernike_basis, zernike_derivatives


class WfsGeometry(BaseModel):
    """The WFS optics: what turns pixels of spot motion into wavefront slope."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    wavelength_um: float = Field(0.91, gt=0)
    beam_mm: float = Field(5.0, gt=0, description="beam diameter on the lenslet array")
    pitch_um: float = Field(136.0, gt=0)
    focal_mm: float = Field(3.2, gt=0, description="lenslet focal length")
    pixel_um: float = Field(5.5, gt=0)
    window_px: int = Field(16, ge=4, le=128, description="centroid window side around each reference spot")
    threshold: float = Field(0.15, ge=0, lt=1, description="fraction of the window maximum subtracted")
    min_flux_fraction: float = Field(0.2, ge=0, description="valid above this share of the median flux")

    @property
    def pitch_px(self) -> float:
        return self.pitch_um / self.pixel_um

    @property
    def beam_radius_px(self) -> float:
        return self.beam_mm * 1000 / 2 / self.pixel_um

    @property
    def waves_per_px_slope(self) -> float:
        """d(W)/du (waves per beam radius) for a spot moved by one pixel."""
        return self.pixel_um * (self.beam_mm * 500.0) / (self.focal_mm * 1000.0 * self.wavelength_um)


@dataclass(frozen=True)
class Subapertures:
    """Reference spot positions (S, 2) as (row, col) pixels, and their pupil coordinates (S, 2) as (y, x)."""

    reference_px: np.ndarray
    pupil_yx: np.ndarray

    @property
    def count(self) -> int:
        return len(self.reference_px)


def grid_subapertures(geometry: WfsGeometry, sensor_shape: tuple[int, int], centre_px=None) -> Subapertures:
    """Subapertures of a square lenslet grid centred on the beam, from the geometry alone.

    The beam centre defaults to the sensor centre and falls on a lenslet corner; every
    lenslet that the beam touches is listed (dark ones are flagged invalid when measured).
    """
    p = geometry.pitch_px
    centre = np.array(centre_px if centre_px is not None else (sensor_shape[0] / 2, sensor_shape[1] / 2), float)
    radius_px = geometry.beam_radius_px
    n = int(np.ceil(2 * radius_px / p))
    n += n % 2
    k = (np.arange(n) - (n - 1) / 2) * p
    ky, kx = np.meshgrid(k, k, indexing="ij")
    near = np.hypot(np.maximum(np.abs(ky) - p / 2, 0), np.maximum(np.abs(kx) - p / 2, 0))
    keep = near < radius_px
    ref = np.stack([ky[keep], kx[keep]], axis=1) + centre
    return Subapertures(ref, (ref - centre) / radius_px)


def find_subapertures(frame: np.ndarray, geometry: WfsGeometry, flux_fraction: float = 0.5) -> Subapertures:
    """Subapertures from a reference frame (a flat wavefront on the lenslets).

    The lenslet grid's phase is found from the frame's row and column profiles folded at the
    pitch; lenslets whose flux reaches `flux_fraction` of the brightest are kept; spot
    positions are then refined by centroiding.  The beam centre is the flux-weighted centre.
    """
    img = np.asarray(frame, float)
    img = np.clip(img - np.median(img), 0, None)
    p = geometry.pitch_px

    def phase(profile: np.ndarray) -> float:
        idx = np.arange(len(profile))
        angle = 2 * np.pi * (idx + 0.5) / p
        z = np.sum(profile * np.exp(1j * angle))
        return (np.angle(z) % (2 * np.pi)) / (2 * np.pi) * p  # spot centre offset in [0, p)

    r0, c0 = phase(img.sum(axis=1)), phase(img.sum(axis=0))
    rows = np.arange(r0, img.shape[0], p)
    cols = np.arange(c0, img.shape[1], p)
    cy, cx = np.meshgrid(rows, cols, indexing="ij")
    centres = np.stack([cy.ravel(), cx.ravel()], axis=1)
    h = geometry.window_px // 2
    keep = (centres[:, 0] >= h) & (centres[:, 0] < img.shape[0] - h) & (centres[:, 1] >= h)
    keep &= centres[:, 1] < img.shape[1] - h
    centres = centres[keep]
    m = ShackHartmann(Subapertures(centres, np.zeros_like(centres)), geometry).measure(frame)
    lit = m.flux >= flux_fraction * m.flux.max()
    refined = m.spots_px[lit]
    weights = m.flux[lit]
    centre = (refined * weights[:, None]).sum(axis=0) / weights.sum()
    return Subapertures(refined, (refined - centre) / geometry.beam_radius_px)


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
        self._median_flux: float | None = None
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
        med = float(np.median(flux)) if self._median_flux is None else self._median_flux
        valid = flux > self.geometry.min_flux_fraction * max(med, 1e-12)
        if self.saturation is not None:
            valid &= peak < self.saturation
        slopes = np.where(valid[:, None], spots - self.sub.reference_px, 0.0)
        return Measurement(spots, flux, valid, slopes)

    def calibrate_flux(self, frame: np.ndarray) -> None:
        """Fix the flux scale for validity from a good frame (else each frame's median is used)."""
        self._median_flux = float(np.median(self.measure(frame).flux))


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


class ZonalReconstructor:
    """Slopes -> wavefront (waves) at the subaperture centres: Southwell least squares, piston removed."""

    def __init__(self, subapertures: Subapertures, geometry: WfsGeometry) -> None:
        ref = subapertures.reference_px
        p = geometry.pitch_px
        ij = np.rint((ref - ref.min(axis=0)) / p).astype(int)
        index = {tuple(k): n for n, k in enumerate(ij)}
        self.pairs = {0: [], 1: []}  # axis -> (a, b) neighbours along that axis
        for n, (i, j) in enumerate(ij):
            for axis, (di, dj) in ((0, (1, 0)), (1, (0, 1))):
                m = index.get((i + di, j + dj))
                if m is not None:
                    self.pairs[axis].append((n, m))
        self.n = len(ref)
        # a step of one pitch in pupil units (beam radii)
        self.step_u = p * geometry.pixel_um / (geometry.beam_mm * 500.0)
        self.geometry = geometry

    def wavefront(self, m: Measurement) -> np.ndarray:
        """W (S,) in waves; invalid subapertures take the value the fit gives them."""
        g = self.geometry.waves_per_px_slope
        rows, rhs = [], []
        for axis in (0, 1):
            for a, b in self.pairs[axis]:
                if not (m.valid[a] and m.valid[b]):
                    continue
                r = np.zeros(self.n)
                r[b], r[a] = 1.0, -1.0
                rows.append(r)
                rhs.append(0.5 * (m.slopes_px[a, axis] + m.slopes_px[b, axis]) * g * self.step_u)
        rows.append(np.ones(self.n))  # piston 0
        rhs.append(0.0)
        w, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
        return w


def modes_to_map(coefficients: np.ndarray, n_pixels: int = 64) -> np.ndarray:
    """A wavefront map (n, n) in waves from Noll coefficients, NaN outside the pupil (for reports)."""
    c = (2 * np.arange(n_pixels) + 1 - n_pixels) / n_pixels
    y, x = np.meshgrid(c, c, indexing="ij")
    w = np.tensordot(np.asarray(coefficients, float), zernike_basis(len(coefficients), x, y), 1)
    w[np.hypot(x, y) > 1] = np.nan
    return w
