"""Settings of the simulated bench (config.toml [sim]); defaults are the paper's bench (docs/conventions.md)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from .bimorph import BimorphSettings


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class AberrationSettings(_Section):
    """Common-path aberration (both paths, static + slow drift) and the NCPA (focus path only)."""

    common_rms_waves: float = Field(0.3, ge=0, description="static common-path aberration, waves RMS")
    common_modes: int = Field(15, ge=4, le=200, description="it holds Noll modes 4..common_modes")
    drift_rms_waves: float = Field(0.02, ge=0, description="RMS of the slow drift (modes 4-10)")
    drift_period_s: float = Field(600.0, gt=0, description="period of the drift, s")
    ncpa_rms_waves: float = Field(0.15, ge=0, description="the focus path's own aberration, waves RMS")
    ncpa_modes: int = Field(21, ge=4, le=200, description="the NCPA holds modes 4..ncpa_modes")


class WfsSettings(_Section):
    """The Shack-Hartmann camera and its rendering; the optics are [wfs] (drivers.wfs_geometry), read by
    the loop and this simulator alike."""

    sensor_px: int = Field(1024, ge=64, le=4096, description="square ROI centred on the beam")
    samples_per_lenslet: int = Field(8, ge=2, le=32, description="pupil samples across a lenslet")
    photons: float = Field(2e7, gt=0, description="photo-electrons per frame at 1 ms exposure, whole beam")
    read_noise_e: float = Field(3.0, ge=0, description="read noise, electrons RMS")
    e_per_adu: float = Field(1.0, gt=0, description="conversion gain at camera gain 1, electrons per ADU")
    bit_depth: int = Field(12, ge=8, le=16, description="ADC bits")
    bias_adu: float = Field(0.0, ge=0, description="the camera's offset, ADU, on every pixel")
    beam_offset_px: tuple[float, float] = Field(
        (0.0, 0.0), description="(row, col) of the beam centre from the sensor centre, px: a decentred pupil"
    )


class FocalSettings(_Section):
    """The focal-spot CCD behind L3."""

    size: int = Field(128, ge=16, le=2048, description="the focal frame is size x size pixels")
    pixel_scale: float = Field(0.25, gt=0, description="lambda F/D per pixel")
    pupil_pixels: int = Field(128, ge=16, le=1024, description="pupil samples across, focal path")
    photons: float = Field(5e6, gt=0, description="photo-electrons per frame at 1 ms exposure")
    background_e: float = Field(2.0, ge=0, description="background per pixel, electrons")
    read_noise_e: float = Field(2.0, ge=0, description="read noise, electrons RMS")
    e_per_adu: float = Field(100.0, gt=0, description="conversion gain at camera gain 1, electrons per ADU")
    bit_depth: int = Field(12, ge=8, le=16, description="ADC bits")
    jitter_lambda_d: float = Field(
        0.2,
        ge=0,
        description="the beam's wander between frames: RMS pointing per axis, lambda/D, drawn afresh for every "
        "frame (a lab sees 0.1-0.3; 0: the planes of a set share their pointing, as no lab's do)",
    )
    bias_adu: float = Field(0.0, ge=0, description="the camera's offset, ADU, on every pixel")
    flip_x: bool = Field(False, description="the camera mirrored left-right (columns reversed)")
    rotation_deg: float = Field(0.0, ge=-180, le=180, description="the camera turned about the optical axis")
    axis_offset_px: tuple[float, float] = Field(
        (0.0, 0.0), description="(row, col) of the optical axis from pixel (H // 2, W // 2), px"
    )
    mirror_scale: float = Field(
        1.0,
        gt=0.5,
        le=1.0,
        description="the focal path images the mirror at this share of the WFS's scale (its pupil spans this share "
        "of the beam): the mirror's shapes, its tilt and the diversity among them, look magnified there; the "
        "aberrations stay as they are",
    )
    mirror_offset: tuple[float, float] = Field(
        (0.02, 0.0),
        description="(x, y) the focal path's view of the mirror off the WFS's, in beam radii (a relay's alignment): "
        "the mirror's defocus then brings tilt at the focal camera, 2 x 4 sqrt(3) x offset lambda/D per wave, so "
        "each diversity plane lands at its own place",
    )


class TimingSettings(_Section):
    realtime: bool = Field(False, description="sleep to frame rates and settling; False: a simulated clock")
    wfs_fps: float = Field(100.0, gt=0, description="WFS frame rate, Hz")
    focal_fps: float = Field(30.0, gt=0, description="focal camera frame rate, Hz")
    dm_settle_s: float = Field(0.01, ge=0, description="mirror settling time after a command, s")


class MountSettings(_Section):
    """The simulated tip/tilt mount (sim.devices.SimTipTiltMount), in the common path before the mirror."""

    waves_per_urad: float = Field(
        0.004, gt=0, description="Noll 2/3 waves RMS of wavefront tilt per urad of the mount's axes (both paths)"
    )
    rotation_deg: float = Field(
        12.0, ge=-180, le=180, description="the mount's axes turned from the WFS's x and y: the loop measures it"
    )
    settle_s: float = Field(0.005, ge=0, description="settling time after a move, s")


class BenchSettings(_Section):
    seed: int = Field(0, ge=0, description="draws the aberrations and the noise")
    mirror: BimorphSettings = BimorphSettings()
    aberrations: AberrationSettings = AberrationSettings()
    wfs: WfsSettings = WfsSettings()
    focal: FocalSettings = FocalSettings()
    timing: TimingSettings = TimingSettings()
    mount: MountSettings = MountSettings()
