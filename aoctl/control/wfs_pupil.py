"""The Shack-Hartmann pupil found on a frame: where the beam is and where the lenslet lattice is.

[wfs] gives the lenslet pitch and the beam's size; where they fall on the sensor is measured.  The
lattice's phase along each axis is that of the frame's profile at the lenslet frequency (spots much
narrower than the pitch make it strong); the beam centre is the frame's centre of light.  Both carry
the mean wavefront tilt of the moment (the loop then holds the pointing it found).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from aoctl.core.errors import InputError
from drivers.wfs_geometry import WfsGeometry

MIN_LATTICE_CONTRAST = 0.3  # |profile at the lenslet frequency| / its mean: well below this there are no spots
MAX_RADIUS_ERROR = 0.2  # the beam's measured radius may differ this much from [wfs] beam_mm


class WfsPupil(BaseModel):
    """Where the beam and the lenslets fall on the WFS sensor (continuous px, pixel (0, 0) spans [0, 1))."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    centre_px: tuple[float, float] = Field(description="(row, col) of the beam centre")
    lenslet_px: tuple[float, float] = Field(description="(row, col) of one lenslet's centre: the lattice's phase")
    radius_px: float = Field(description="the beam's radius as measured (the loop uses [wfs] beam_mm)")
    contrast: float = Field(description="the lattice's contrast, smaller of the two axes (1: point-like spots)")

    def summary(self) -> str:
        return (
            f"WFS pupil: beam centre ({self.centre_px[0]:.1f}, {self.centre_px[1]:.1f}) px, radius "
            f"{self.radius_px:.0f} px, lenslet lattice at ({self.lenslet_px[0]:.2f}, {self.lenslet_px[1]:.2f}) px"
        )


def find_pupil(frame: np.ndarray, geometry: WfsGeometry) -> WfsPupil:
    """The beam and lattice on `frame`; InputError when it shows no lenslet spots or a beam of another size."""
    f = np.asarray(frame, float)
    f = f - np.median(f)  # the spots cover a small share of the sensor: the median is the dark level
    noise = 1.4826 * np.median(np.abs(f[f <= 0])) if np.any(f < 0) else 0.0
    f = np.where(f > 5 * noise, f, 0.0)
    total = f.sum()
    if not total > 0:
        raise InputError("WFS pupil: the frame holds no light (is the beam on the sensor?)")
    pitch = geometry.pitch_px
    lattice, contrast = [], []
    for axis in (0, 1):  # rows, then columns
        profile = f.sum(axis=1 - axis)
        x = np.arange(len(profile)) + 0.5
        component = np.sum(profile * np.exp(-2j * np.pi * x / pitch))
        contrast.append(abs(component) / profile.sum())
        lattice.append((-np.angle(component) / (2 * np.pi)) * pitch % pitch)  # a spot at x0: angle -2 pi x0 / p
    rows, cols = np.arange(f.shape[0]) + 0.5, np.arange(f.shape[1]) + 0.5
    cy, cx = f.sum(axis=1) @ rows / total, f.sum(axis=0) @ cols / total
    r2 = (f.sum(axis=1) @ (rows - cy) ** 2 + f.sum(axis=0) @ (cols - cx) ** 2) / total
    radius = math.sqrt(2 * r2)  # a uniformly lit disc of radius R has a mean square radius R^2 / 2
    pupil = WfsPupil(
        centre_px=(float(cy), float(cx)),
        lenslet_px=(float(lattice[0]), float(lattice[1])),
        radius_px=radius,
        contrast=float(min(contrast)),
    )
    if pupil.contrast < MIN_LATTICE_CONTRAST:
        raise InputError(
            f"WFS pupil: no lenslet lattice of {pitch:.1f} px pitch in the frame (contrast {pupil.contrast:.2f}, "
            f"need {MIN_LATTICE_CONTRAST}): check [wfs] pitch_um and pixel_um, and the WFS focus"
        )
    expected = geometry.beam_radius_px
    if abs(radius / expected - 1) > MAX_RADIUS_ERROR:
        raise InputError(
            f"WFS pupil: the beam's radius on the sensor is {radius:.0f} px, [wfs] beam_mm gives {expected:.0f} px: "
            "check beam_mm and pixel_um, or whether the beam is clipped"
        )
    return pupil
