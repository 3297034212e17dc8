"""Preprocessing of recorded focal frames into field amplitudes (docs/conventions.md).

Subtract the median of a peripheral background region, clip negatives, centre on the
centre of mass (whole pixels, zero fill), normalise by the maximum, take the square root.
"""

from __future__ import annotations

import numpy as np

from aoctl.core.errors import InputError

BORDER_FRACTION = 1.0 / 16.0  # width of the peripheral background frame, fraction of the side


def border_pixels(frames: np.ndarray, border: int | None = None) -> np.ndarray:
    """The pixels (flat) of the peripheral ring `border` pixels wide of frames (..., H, W), all frames
    pooled; by default 1/16 of the shorter side."""
    f = np.asarray(frames)
    h, w = f.shape[-2:]
    b = border if border is not None else max(1, int(round(min(h, w) * BORDER_FRACTION)))
    b = min(b, (min(h, w) - 1) // 2) if min(h, w) > 2 else 1
    edge = [f[..., :b, :], f[..., -b:, :], f[..., b:-b, :b], f[..., b:-b, -b:]]
    return np.concatenate([e.ravel() for e in edge])


def background_level(frames: np.ndarray, border: int | None = None) -> float:
    """Median (counts) of the border ring of frames (..., H, W) (border_pixels).  The one background
    estimate of recorded frames."""
    return float(np.median(border_pixels(frames, border)))


def centre_on_mass(frame: np.ndarray) -> np.ndarray:
    """Shift by whole pixels so the centre of mass lands on pixel (H // 2, W // 2); zero fill."""
    h, w = frame.shape
    total = frame.sum()
    rows, cols = np.arange(h), np.arange(w)
    cy = (frame.sum(axis=1) @ rows) / total
    cx = (frame.sum(axis=0) @ cols) / total
    dy, dx = int(round(h // 2 - cy)), int(round(w // 2 - cx))
    out = np.zeros_like(frame)
    src_r = slice(max(0, -dy), min(h, h - dy))
    dst_r = slice(max(0, dy), min(h, h + dy))
    src_c = slice(max(0, -dx), min(w, w - dx))
    dst_c = slice(max(0, dx), min(w, w + dx))
    out[dst_r, dst_c] = frame[src_r, src_c]
    return out


def intensity_to_amplitude(frame: np.ndarray, border: int | None = None, where: str = "frame") -> np.ndarray:
    """One recorded intensity frame (H, W) -> normalised field amplitude (H, W)."""
    f = np.asarray(frame, float)
    f = np.clip(f - background_level(f, border), 0.0, None)
    if not f.max() > 0:
        raise InputError(f"{where} has no signal above its background")
    f = centre_on_mass(f)
    return np.sqrt(f / f.max())


def normalise_amplitude(frame: np.ndarray, where: str = "frame") -> np.ndarray:
    """A field-amplitude frame normalised by its maximum."""
    f = np.asarray(frame, float)
    if np.any(f < 0):
        raise InputError(f"{where}: field amplitudes cannot be negative")
    if not f.max() > 0:
        raise InputError(f"{where} is all zero")
    return f / f.max()
