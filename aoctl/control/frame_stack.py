"""Several focal frames of one plane as one: each moved onto their mean position, then averaged (shift-and-add).

The beam wanders between exposures (air, vibration), so the frames of one plane lie a few
tenths of lambda F/D apart; their plain mean is the spot blurred by that wander, which no
single-exposure model explains and which lowers the Strehl it shows.  Defocus and the
aberration are the same in every frame of a plane, so their centroids differ by the
pointing alone: each frame is moved by the difference of its centroid from the frames'
mean centroid (a Fourier shift, sub-pixel; a focal intensity sampled finer than lambda F/D / 2
is band-limited, so the shift loses nothing) and the moved frames are averaged.  What is
left between the planes of a set, each plane's mean pointing, the reconstruction fits
(calibration.lbfgs: each plane its own tip/tilt).
"""

from __future__ import annotations

import cv2
import numpy as np

from calibration.preprocess import background_level

BORDER_PX = 4  # a focal frame's background: the median of its outer 4 pixels (calibration.preprocess)


def centroid_px(frame: np.ndarray) -> np.ndarray:
    """(row, col) centroid in pixels of one frame (H, W) above its border's median level."""
    f = np.clip(np.asarray(frame, float) - background_level(frame, BORDER_PX), 0.0, None)
    total = f.sum()
    if not total > 0:
        return np.array([(frame.shape[0] - 1) / 2, (frame.shape[1] - 1) / 2])
    return np.array([f.sum(axis=1) @ np.arange(f.shape[0]), f.sum(axis=0) @ np.arange(f.shape[1])]) / total


def fourier_shift(frame: np.ndarray, shift_px: np.ndarray) -> np.ndarray:
    """`frame` (H, W) moved by shift_px (rows, cols), sub-pixel, periodic."""
    h, w = frame.shape
    ky, kx = np.fft.fftfreq(h)[:, None], np.fft.fftfreq(w)[None, :]
    phase = np.exp(-2j * np.pi * (ky * shift_px[0] + kx * shift_px[1]))
    return np.fft.ifft2(np.fft.fft2(frame) * phase).real


def offsets_px(frames: np.ndarray, target_px: np.ndarray | None = None) -> np.ndarray:
    """Each frame's centroid (M, 2) from `target_px` (row, col), by default from the frames' mean centroid."""
    centres = np.stack([centroid_px(x) for x in frames])
    return centres - (centres.mean(axis=0) if target_px is None else np.asarray(target_px, float))


def aligned_mean(frames: np.ndarray, full_scale: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The frames (M, H, W) of one plane moved onto their mean centroid and averaged, and each frame's
    offset (M, 2) pixels from that mean.  Frames with a pixel at `full_scale` are averaged unmoved:
    a clipped plateau moved by a Fourier shift would ring and hide the saturation."""
    f = np.asarray(frames, float)
    offsets = offsets_px(f)
    if len(f) == 1 or (full_scale is not None and np.any(f >= full_scale)):
        return f.mean(axis=0), offsets
    return np.mean([fourier_shift(x, -d) for x, d in zip(f, offsets, strict=True)], axis=0), offsets


def moved_onto(frames: np.ndarray, target_px: np.ndarray | None = None) -> np.ndarray:
    """The frames (M, H, W) each moved (Fourier shift) so that its centroid lies on `target_px` (row, col),
    by default on their mean centroid."""
    f = np.asarray(frames, float)
    return np.stack([fourier_shift(x, -d) for x, d in zip(f, offsets_px(f, target_px), strict=True)])


def aligned_saturated_mean(
    frames: np.ndarray, full_scale: float, target_px: np.ndarray | None = None, margin_px: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """Frames (M, H, W) that saturate on purpose (a long exposure for the halo) moved onto `target_px`
    (the centroid, (row, col) px, of a frame clipped the same way; default their mean centroid) and
    averaged, and the mask (H, W) of the pixels not to be trusted: those at or near full scale in any
    moved frame, grown by `margin_px`, where the clipped plateau's Fourier shift rings.

    Clipping does not move a centroid differently from frame to frame, so their differences are the
    pointing's as for unsaturated frames."""
    moved = moved_onto(frames, target_px)
    near = (moved >= 0.95 * full_scale).any(axis=0)
    kernel = np.ones((2 * margin_px + 1, 2 * margin_px + 1), np.uint8)
    return moved.mean(axis=0), cv2.dilate(near.astype(np.uint8), kernel).astype(bool)
