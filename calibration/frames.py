"""Recorded intensity frames -> what the frame objective needs: frames, masks, weights.

Nothing is subtracted, clipped, shifted or normalised: the frames go to the objective as
the camera recorded them (in ADU).  This module only decides how much each pixel is
trusted: 0 for saturated and hot pixels, 1 / variance for the rest, with the variance
from the camera's gain and read noise where they are given, else measured in the frames
themselves (`frame_noise`).  What it finds is said in notes, per sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from aoctl.core.errors import InputError

from .dataset import PhaseDiversitySet
from .frame_defects import full_scale, hot_pixels
from .frame_noise import NoiseModel, band_fraction, estimate_noise, split_band
from .lbfgs import RecordedFrames

MASK_MARGIN_PX = 4  # pixels this close to a masked one are left out of the noise estimate
MIN_USABLE_FRACTION = 0.5  # a plane with fewer usable pixels than this is refused


@dataclass(frozen=True)
class CameraNoise:
    """What is known of the camera: gain (electrons per ADU) and read noise (electrons)."""

    gain_e_per_adu: float
    read_noise_e: float


@dataclass
class FramePreparation:
    """Frames and weights ready for the objective, and what was found on the way."""

    frames: RecordedFrames
    saturation: float | None
    saturation_source: str
    noise: list[list[NoiseModel]]  # per sample and plane (cameras expose each plane on its own)
    masked: np.ndarray  # (S, K) pixels masked per plane
    notes: list[list[str]] = field(default_factory=list)  # per sample


def _dilate(masks: np.ndarray, radius: int) -> np.ndarray:
    """Each (H, W) mask of (..., H, W) grown by `radius` pixels in x and y (a square)."""
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    flat = masks.reshape(-1, *masks.shape[-2:]).astype(np.uint8)
    return np.stack([cv2.dilate(m, kernel) for m in flat]).reshape(masks.shape).astype(bool)


def _robust_sigma(frames: np.ndarray, pixel_scale: float) -> float:
    """Noise (ADU) from the median absolute value of the frames beyond the band."""
    frac = band_fraction(frames.shape[-2:], pixel_scale)
    highs = [split_band(f, pixel_scale)[1] for f in frames]
    return float(np.median(np.abs(highs)) / 0.6745 / np.sqrt(max(frac, 1e-3)))


def prepare_frames(
    images: np.ndarray,
    pixel_scale: float,
    saturation: float | None = None,
    camera: CameraNoise | None = None,
    diversity: np.ndarray | None = None,
) -> FramePreparation:
    """Masks, noise model and weights for intensity frames (S, K, H, W) in ADU."""
    raw = np.asarray(images)
    level, source = full_scale(raw, saturation)
    frames = raw.astype(np.float64)
    n_s, n_k = frames.shape[:2]
    weights = np.empty_like(frames)
    masked = np.zeros((n_s, n_k), int)
    noises, notes = [], []
    integer = raw.dtype.kind in "ui" or bool(np.all(frames == np.round(frames)))
    for s in range(n_s):
        mine: list[str] = []
        sample = frames[s]
        bad = np.zeros(sample.shape, bool)
        if level is not None:
            saturated = sample >= level
            bad |= saturated
            for k in np.flatnonzero(saturated.any(axis=(-2, -1))):
                mine.append(
                    f"plane {_plane(k, diversity)}: {int(saturated[k].sum())} saturated pixels "
                    f"(>= {level:g}, from {source}) masked"
                )
        sigma = _robust_sigma(sample, pixel_scale)
        for k in range(n_k):
            base = float(np.percentile(sample[k], 2.0))
            hot = hot_pixels(sample[k], base, sigma, pixel_scale) & ~bad[k]
            if hot.any():
                mine.append(f"plane {_plane(k, diversity)}: {int(hot.sum())} hot pixel(s) masked")
                bad[k] |= hot
        usable = ~bad
        for k in range(n_k):
            if usable[k].mean() < MIN_USABLE_FRACTION:
                raise InputError(
                    f"sample {s}, plane {_plane(k, diversity)}: only {usable[k].mean():.0%} of the pixels "
                    "are usable (saturated or hot)"
                )
        trusted = usable & ~_dilate(bad, MASK_MARGIN_PX)
        planes = []
        for k in range(n_k):
            if camera is not None:
                noise = NoiseModel.from_camera(camera.gain_e_per_adu, camera.read_noise_e, integer)
            else:
                noise = estimate_noise(sample[k], trusted[k], pixel_scale, integer)
            if noise is None:
                noise = NoiseModel(0.0, 0.0, "none")
                if k == 0:
                    mine.append("noise not measurable (frames coarser than lambda F/D / 2.3): Poisson-like weights")
            low = split_band(np.where(usable[k], sample[k], np.median(sample[k])), pixel_scale)[0]
            signal = low - np.percentile(low[usable[k]], 2.0)
            weights[s, k] = np.where(usable[k], 1.0 / noise.variance(signal, float(signal.max())), 0.0)
            planes.append(noise)
        masked[s] = bad.sum(axis=(-2, -1))
        noises.append(planes)
        notes.append(mine)
    return FramePreparation(RecordedFrames(frames, weights), level, source, noises, masked, notes)


def _plane(k: int, diversity: np.ndarray | None) -> str:
    return f"{k}" if diversity is None else f"{k} (diversity {float(diversity[k]):+g})"


def prepare_set(
    data: PhaseDiversitySet, saturation: float | None = None, camera: CameraNoise | None = None
) -> FramePreparation:
    """A phase-diversity set as recorded frames for the frame objective, with the network's preview.

    Intensity sets go as recorded; amplitude sets (|E|, no camera) as |E|^2.  `saturation`
    and `camera` override what the set carries.
    """
    data.check_frames(refuse_saturated=False)
    if camera is None and data.gain is not None:
        camera = CameraNoise(data.gain, data.read_noise or 0.0)
    preview = data.amplitudes(refuse_saturated=False)
    if data.kind == "amplitude":
        images = np.asarray(data.images, float) ** 2
        prep = prepare_frames(images, data.pixel_scale, None, camera, data.diversity)
    else:
        level = saturation if saturation is not None else data.saturation
        prep = prepare_frames(data.images, data.pixel_scale, level, camera, data.diversity)
    frames = prep.frames
    prep.frames = RecordedFrames(frames.images, frames.weights, preview)
    return prep
