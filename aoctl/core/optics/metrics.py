"""Wavefront and image quality metrics: residual RMS, efficiency, Strehl ratio.

Coefficients are Noll (index 0 = j=1) in waves; piston and tip/tilt (indices 0..2)
are not sensed by focal images and are excluded from every RMS here.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # torch only where an image is measured: a thin client may use the coefficient metrics
    from .imaging import PhaseDiversityModel
    from .pupil import Pupil

PISTON_TILT = 3  # number of leading Noll modes removed (j = 1, 2, 3)


def _pad_to_same(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(a.shape[-1], b.shape[-1])
    pad = lambda c: np.concatenate([c, np.zeros(c.shape[:-1] + (n - c.shape[-1],))], axis=-1)  # noqa: E731
    return pad(a), pad(b)


def wavefront_rms(coefficients: np.ndarray) -> np.ndarray:
    """RMS over the unit pupil (waves) of a Noll expansion, piston and tilt removed."""
    c = np.asarray(coefficients, float)
    return np.sqrt(np.sum(c[..., PISTON_TILT:] ** 2, axis=-1))


def residual_rms(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """RMS (waves) of estimate - truth over the pupil, piston and tilt removed.

    Exact for orthonormal Noll modes; vectors of different lengths are zero-padded.
    """
    e, t = _pad_to_same(estimate, truth)
    return wavefront_rms(e - t)


def map_rms(wavefront: np.ndarray, pupil: Pupil) -> np.ndarray:
    """RMS (waves) of a sampled wavefront map over the aperture, piston and tilt removed."""
    w = np.asarray(wavefront, float)
    mask = pupil.mask & (pupil.aperture >= 0.5)
    tilt = pupil.fit(w, PISTON_TILT)
    rest = w - np.tensordot(tilt, pupil.basis(PISTON_TILT), axes=(-1, 0))
    return np.sqrt(np.mean(rest[..., mask] ** 2, axis=-1))


def efficiency(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The paper's efficiency 1 - RMS(estimate - truth) / RMS(truth); nan where RMS(truth) = 0."""
    r = residual_rms(estimate, truth)
    t = wavefront_rms(truth)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(t > 0, 1.0 - r / np.where(t > 0, t, 1.0), np.nan)


def strehl_from_field(pupil_field: np.ndarray, amplitude: np.ndarray) -> np.ndarray:
    """Strehl ratio of a pupil field: on-axis intensity against the unaberrated field's, same energy.

    S = |sum U|^2 / (sum A)^2 * sum A^2 / sum |U|^2; tip/tilt in the field counts as an aberration.
    """
    u = np.asarray(pupil_field)
    a = np.asarray(amplitude, float)
    energy_ratio = np.sum(a**2) / np.sum(np.abs(u) ** 2, axis=(-2, -1))
    return np.abs(u.sum(axis=(-2, -1))) ** 2 / a.sum() ** 2 * energy_ratio


NYQUIST_PIXEL_SCALE = 0.5  # lambda F/D per pixel: finer than this, a focal intensity is band-limited


def interpolated_peak(image: np.ndarray, steps: tuple[float, ...] = (1 / 8, 1 / 64)) -> tuple[float, float, float]:
    """The continuous maximum of a band-limited image (H, W), by its Fourier series evaluated on finer
    and finer grids about the brightest pixel: (value, row, col), rows and cols in pixels.

    A focal intensity sampled finer than NYQUIST_PIXEL_SCALE is band-limited, so this is its peak
    wherever the spot falls between pixels (the brightest pixel alone varies by about 8 % with that
    at 0.25 lambda F/D per pixel)."""
    f = np.fft.fft2(np.asarray(image, float))
    h, w = f.shape
    ky, kx = np.fft.fftfreq(h), np.fft.fftfreq(w)
    row, col = (float(v) for v in np.unravel_index(int(np.argmax(image)), image.shape))
    half = 1.0
    for step in steps:
        offsets = np.arange(-half, half + step / 2, step)
        ey = np.exp(2j * np.pi * np.outer(row + offsets, ky))  # (n, H)
        ex = np.exp(2j * np.pi * np.outer(kx, col + offsets))  # (W, n)
        values = (ey @ f @ ex).real / (h * w)
        i, j = np.unravel_index(int(np.argmax(values)), values.shape)
        row, col, peak = row + offsets[i], col + offsets[j], float(values[i, j])
        half = step
    return peak, row, col


def _subpixel_peak(image: np.ndarray) -> tuple[float, float]:
    """Peak position (row, col) of an image by a separable parabola through the 3 x 3 maximum."""
    r, c = np.unravel_index(int(np.argmax(image)), image.shape)

    def vertex(m1: float, m0: float, p1: float) -> float:
        den = m1 - 2 * m0 + p1
        return 0.0 if den >= 0 else float(np.clip(0.5 * (m1 - p1) / den, -0.5, 0.5))

    h, w = image.shape
    dr = vertex(image[r - 1, c], image[r, c], image[r + 1, c]) if 0 < r < h - 1 else 0.0
    dc = vertex(image[r, c - 1], image[r, c], image[r, c + 1]) if 0 < c < w - 1 else 0.0
    return r + dr, c + dc


def _diffraction_limited(model: PhaseDiversityModel, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Unaberrated images (len(rows), H, W) with the spot at the given pixel positions.

    Noll Z2 = 2 x (radius 1) = 4 x / D, so a coefficient t moves the spot 4 t lambda F/D.
    """
    h, w = model.shape
    c = np.zeros((len(rows), model.n_modes))
    c[:, 1] = (np.asarray(cols) - w // 2) * model.pixel_scale / 4.0
    c[:, 2] = (np.asarray(rows) - h // 2) * model.pixel_scale / 4.0
    import torch

    with torch.no_grad():
        return model.intensity(c, [0.0])[:, 0].double().cpu().numpy()


def strehl_from_image(image: np.ndarray, model: PhaseDiversityModel, background: float = 0.0) -> float:
    """Strehl ratio of a focal intensity image: its peak against the diffraction-limited peak, both
    per unit of the flux in the frame (light outside the frame is not counted in either).

    `image` is (H, W) intensity at the model's pixel scale.  Sampled finer than NYQUIST_PIXEL_SCALE,
    the image's peak is its continuous maximum (interpolated_peak) and the reference's the model's
    unaberrated spot centred on a pixel, so neither depends on where the spot falls between pixels.
    Coarser, the reference is the unaberrated image placed (by a tilt, to a fiftieth of a pixel) where
    it best matches the image, and the brightest pixels are compared.
    """
    img = np.asarray(image, float) - background
    if img.shape != model.shape:
        raise ValueError(f"image is {img.shape}, the model expects {model.shape}")
    if not np.all(np.isfinite(img)):
        raise ValueError("image holds NaN or inf")
    flux = img.sum()
    if not flux > 0:
        raise ValueError("image has no light above the background")
    if model.n_modes < 3:
        raise ValueError("the Strehl reference model needs at least 3 modes (tip/tilt)")
    h, w = model.shape
    if model.pixel_scale <= NYQUIST_PIXEL_SCALE:
        ref = _diffraction_limited(model, np.array([h // 2]), np.array([w // 2]))[0]
        return float(interpolated_peak(img)[0] / flux / (ref[h // 2, w // 2] / ref.sum()))
    row, col = _subpixel_peak(img)
    for half, step in ((0.6, 0.1), (0.1, 0.02)):
        offsets = np.arange(-half, half + step / 2, step)
        rr, cc = np.meshgrid(row + offsets, col + offsets, indexing="ij")
        refs = _diffraction_limited(model, rr.ravel(), cc.ravel())
        match = np.einsum("hw,khw->k", img, refs) / np.sqrt(np.einsum("khw,khw->k", refs, refs))
        best = int(np.argmax(match))
        row, col = rr.ravel()[best], cc.ravel()[best]
    ref = refs[best] * flux / refs[best].sum()
    return float(img.max() / ref.max())
