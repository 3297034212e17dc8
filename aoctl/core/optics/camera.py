"""Camera model for synthetic focal images: photons, background, read noise, bit depth, saturation."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class CameraModel(BaseModel):
    """A linear camera: intensity -> photo-electrons -> ADU.

    `photons` is the total signal in the frame (photo-electrons, quantum efficiency folded
    in); `background` and `read_noise` are per pixel in electrons; `gain` in electrons per
    ADU (unless `peak_fraction` sets it); the output is clipped at 2**bit_depth - 1
    (saturation) and rounded.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    photons: float = Field(1e5, gt=0)
    background: float = Field(0.0, ge=0)
    read_noise: float = Field(0.0, ge=0)
    gain: float = Field(1.0, gt=0)
    bit_depth: int = Field(8, ge=1, le=32)
    photon_noise: bool = True
    peak_fraction: float | None = Field(
        0.8,
        gt=0,
        description="auto exposure: gain set so the noiseless peak sits at this fraction of "
        "full scale (above 1 saturates); None uses `gain`",
    )

    @property
    def full_scale(self) -> int:
        return 2**self.bit_depth - 1

    def expose(self, intensity: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Frames in ADU (float array of integers) from intensity (..., H, W) of any scale."""
        i = np.clip(np.asarray(intensity, float), 0.0, None)
        total = i.sum(axis=(-2, -1), keepdims=True)
        if np.any(total <= 0):
            raise ValueError("an intensity image with no light cannot be exposed")
        electrons = i / total * self.photons + self.background
        if self.photon_noise:
            electrons = rng.poisson(electrons).astype(float)
        if self.read_noise:
            electrons = electrons + rng.normal(0.0, self.read_noise, electrons.shape)
        gain = self.gain
        if self.peak_fraction is not None:
            peak = (i / total * self.photons + self.background).max(axis=(-2, -1), keepdims=True)
            gain = peak / (self.peak_fraction * self.full_scale)
        return np.clip(np.round(electrons / gain), 0, self.full_scale)
