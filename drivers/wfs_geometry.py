"""The Shack-Hartmann sensor's geometry (config.toml [wfs]): the lenslet array, its camera's pixels and
how spots are windowed.  One description, read by the loop's centroiding and by the simulator alike."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class WfsGeometry(BaseModel):
    """The WFS optics: what turns pixels of spot motion into wavefront slope."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    wavelength_um: float = Field(0.91, gt=0, description="the WFS light's wavelength, um")
    beam_mm: float = Field(5.0, gt=0, description="beam diameter on the lenslet array")
    pitch_um: float = Field(136.0, gt=0, description="lenslet pitch, um")
    focal_mm: float = Field(3.2, gt=0, description="lenslet focal length")
    pixel_um: float = Field(5.5, gt=0, description="WFS camera pixel, um")
    window_px: int = Field(16, ge=4, le=128, description="centroid window side around each reference spot")
    threshold: float = Field(0.15, ge=0, lt=1, description="fraction of the window maximum subtracted")
    min_flux_fraction: float = Field(0.2, ge=0, description="valid above this share of the median flux")
    find_pupil: bool = Field(
        True,
        description="find the beam centre and the lenslet lattice on a WFS frame when the loop is built; false: "
        "the beam centred on the sensor with a lenslet corner at its centre",
    )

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
