"""Noise of recorded focal frames: variance per pixel = photon_slope x signal + read_variance (ADU^2).

A focal intensity is band-limited: |E|^2 is the Fourier transform of the pupil's
autocorrelation, so at p lambda F/D per pixel its spectrum is zero beyond p cycles per
pixel.  At the usual sampling (p = 0.25) 80 % of the frame's spatial frequencies hold
noise only.  The high-passed frame beyond the band therefore measures the noise pixel by
pixel without any model of the spot, and its regression on the low-passed (denoised)
frame gives the photon slope and the read-noise floor.  A camera whose gain and read
noise are known gives them directly (`NoiseModel.from_camera`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BAND_MARGIN = 1.15  # frequencies beyond 1.15 p cycles per pixel are taken as noise only
MIN_NOISE_BAND = 0.15  # the estimate needs at least this fraction of the spectrum beyond the band
EDGE_PX = 3  # the frame's periodic edges leak signal beyond the band: left out of the regression
# Floors for frames without measurable noise (noiseless simulations): as if the peak held
# 1e6 photo-electrons, with a read-noise variance of 1e-3 of the peak's photon variance.
PEAK_ELECTRONS_FLOOR = 1e6
READ_FLOOR = 1e-3


@dataclass(frozen=True)
class NoiseModel:
    """variance (ADU^2) = photon_slope (ADU per ADU of signal) x max(signal, 0) + read_variance."""

    photon_slope: float
    read_variance: float
    source: str  # "camera" (given gain and read noise) or "frames" (estimated)

    @classmethod
    def from_camera(cls, gain_e_per_adu: float, read_noise_e: float, integer: bool = True) -> NoiseModel:
        """A linear camera: signal S ADU is S x gain electrons, Poisson; read noise in electrons."""
        if not gain_e_per_adu > 0 or not read_noise_e >= 0:
            raise ValueError("gain must be > 0 electrons per ADU and read noise >= 0 electrons")
        quantisation = 1.0 / 12.0 if integer else 0.0
        return cls(1.0 / gain_e_per_adu, (read_noise_e / gain_e_per_adu) ** 2 + quantisation, "camera")

    def variance(self, signal: np.ndarray, peak: float) -> np.ndarray:
        """Per-pixel variance (ADU^2) of frames with this expected signal above background."""
        slope = max(self.photon_slope, peak / PEAK_ELECTRONS_FLOOR)
        floor = max(self.read_variance, READ_FLOOR * slope * peak)
        return slope * np.clip(signal, 0.0, None) + floor


def noise_band(shape: tuple[int, int], pixel_scale: float) -> np.ndarray:
    """(H, W // 2 + 1) rfft2 mask of the frequencies beyond the band of a focal intensity."""
    fy = np.fft.fftfreq(shape[0])[:, None]
    fx = np.fft.rfftfreq(shape[1])[None, :]
    return np.hypot(fy, fx) > BAND_MARGIN * pixel_scale


def band_fraction(shape: tuple[int, int], pixel_scale: float) -> float:
    """Fraction of all H x W spatial frequencies that lie beyond the band."""
    fy = np.fft.fftfreq(shape[0])[:, None]
    fx = np.fft.fftfreq(shape[1])[None, :]
    return float(np.mean(np.hypot(fy, fx) > BAND_MARGIN * pixel_scale))


def split_band(frame: np.ndarray, pixel_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(low, high): the frame within the band (denoised signal) and beyond it (noise only)."""
    f = np.asarray(frame, float)
    spectrum = np.fft.rfft2(f)
    out = noise_band(f.shape, pixel_scale)
    high = np.fft.irfft2(np.where(out, spectrum, 0.0), s=f.shape)
    return f - high, high


def estimate_noise(
    frame: np.ndarray, usable: np.ndarray, pixel_scale: float, integer: bool = False, bins: int = 24
) -> NoiseModel | None:
    """Noise model of one frame (H, W) from its `usable` pixels; None if the frame is too
    coarsely sampled to separate noise from signal.  Integer frames have at least the
    rounding's 1/12 ADU^2.

    With independent pixel noise of variance v_j, the high-passed frame (kernel h) has
    E[high_i^2] = sum_j h_ij^2 v_j: the variance model a s + c seen through the squared
    kernel.  So high^2 is regressed on (h^2 * s) and on sum(h^2) = the band fraction, in
    bins of the smoothed signal (bin means: the model is linear, so means stay exact).
    """
    h, w = frame.shape
    frac = band_fraction((h, w), pixel_scale)
    if frac < MIN_NOISE_BAND:
        return None
    inner = np.zeros((h, w), bool)
    inner[EDGE_PX : h - EDGE_PX, EDGE_PX : w - EDGE_PX] = True
    low, high = split_band(frame, pixel_scale)
    signal = np.clip(low - np.percentile(low[usable], 2.0), 0.0, None)
    kernel = np.fft.irfft2(noise_band((h, w), pixel_scale).astype(float), s=(h, w))
    seen = np.fft.irfft2(np.fft.rfft2(signal) * np.fft.rfft2(kernel * kernel), s=(h, w))
    keep = usable & inner
    x_all, y_all = seen[keep], high[keep] ** 2
    order = np.argsort(x_all)
    centres, variances = [], []
    for chunk in np.array_split(order, bins):
        if chunk.size < 16:
            continue
        centres.append(np.mean(x_all[chunk]))
        variances.append(np.mean(y_all[chunk]))
    slope, read = _nonnegative_line(np.asarray(centres), np.asarray(variances))
    read /= frac
    return NoiseModel(slope, max(read, 1.0 / 12.0) if integer else read, "frames")


def _nonnegative_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """y = a x + c with a, c >= 0 by least squares, relative errors (bins of rising variance)."""
    wts = 1.0 / np.maximum(y, np.finfo(float).tiny)
    design = np.stack([x, np.ones_like(x)], axis=1) * wts[:, None]
    (a, c), *_ = np.linalg.lstsq(design, y * wts, rcond=None)
    if a < 0:
        return 0.0, float(max(np.average(y, weights=wts**2), 0.0))
    if c < 0:
        a = float(np.sum(x * y * wts**2) / max(np.sum(x * x * wts**2), np.finfo(float).tiny))
        return max(a, 0.0), 0.0
    return float(a), float(c)
