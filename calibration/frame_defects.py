"""Pixels a reconstruction must not trust: saturated and hot pixels of recorded frames.

Saturation comes from the camera's full scale: given (`--saturation`, the file key
`saturation`), the maximum of an integer image type, or found in the frames: a plateau
of pixels at exactly 2^n - 1 (n = 8 ... 16) is a camera of n bits clipping inside a wider
file.  Saturated pixels are masked, not the frame refused.

A hot pixel (or a cosmic-ray hit) is a single pixel far above all of its eight
neighbours.  A sampled focal spot cannot do that: at p <= HOT_MAX_PIXEL_SCALE lambda F/D
per pixel even a diffraction-limited core falls by less than half from a pixel to its
neighbour, so a pixel more than twice its brightest neighbour's signal, and above it by
many times the noise, is not light.
"""

from __future__ import annotations

import numpy as np

CAMERA_BITS = (8, 10, 12, 14, 16)
HOT_MAX_PIXEL_SCALE = 0.35  # lambda F/D per pixel: coarser sampling could make a real one-pixel core
HOT_RATIO = 2.0  # hot: signal more than this times the brightest neighbour's
HOT_SIGMAS = 10.0  # ... and above it by this many times the frame's noise


def detected_full_scale(frames: np.ndarray) -> float | None:
    """2^n - 1 where the frames' maximum sits exactly at it on two pixels or more, else None."""
    peak = float(np.max(frames))
    for bits in CAMERA_BITS:
        full = float(2**bits - 1)
        if peak == full and np.count_nonzero(frames == full) >= 2:
            return full
    return None


def full_scale(frames: np.ndarray, given: float | None) -> tuple[float | None, str]:
    """The saturation level (units of the frames) and where it came from."""
    if given is not None:
        return float(given), "given"
    found = detected_full_scale(frames)
    if found is not None:
        return found, f"a plateau at {found:g} (a {int(np.log2(found + 1))}-bit camera)"
    if frames.dtype.kind == "u":
        return float(np.iinfo(frames.dtype).max), f"the {frames.dtype} image type"
    return None, "none"


def _neighbour_max(frame: np.ndarray) -> np.ndarray:
    """Maximum over the eight neighbours of every pixel (edges: the neighbours that exist)."""
    padded = np.pad(frame, 1, mode="constant", constant_values=-np.inf)
    h, w = frame.shape
    shifted = [padded[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w] for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    return np.max(shifted, axis=0)


def hot_pixels(frame: np.ndarray, background: float, sigma: float, pixel_scale: float) -> np.ndarray:
    """Boolean mask of isolated hot pixels in one frame (ADU, `sigma` its noise in ADU)."""
    if pixel_scale > HOT_MAX_PIXEL_SCALE:
        return np.zeros(frame.shape, bool)
    f = np.asarray(frame, float)
    neighbours = _neighbour_max(f)
    excess = f - neighbours
    return (excess > (HOT_RATIO - 1.0) * np.clip(neighbours - background, 0.0, None)) & (excess > HOT_SIGMAS * sigma)
