"""Shack-Hartmann frames rendered by propagation through each lenslet.

The lenslet array (square pitch, centred on the beam) cuts the WFS pupil field into
subapertures; each is sampled on a few points and propagated by a matrix Fourier
transform straight onto the camera pixels under it (pixel grid and lenslet grid are
incommensurate, so each lenslet gets its own sub-pixel offsets).  All lenslets run as
one batched matrix product.  Pupil coordinates are normalised to the beam radius.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from drivers.wfs_geometry import WfsGeometry

from .settings import WfsSettings


class ShackHartmannRenderer:
    """Noiseless spot images (photo-electrons) of wavefront samples at `sample_x, sample_y`."""

    def __init__(self, optics: WfsGeometry, camera: WfsSettings) -> None:
        self.optics, self.s = optics, camera
        s, o = camera, optics
        radius_um = o.beam_mm * 500.0
        n_side = math.ceil(o.beam_mm * 1000.0 / o.pitch_um)
        n_side += n_side % 2  # even: the beam centre falls on a lenslet corner
        centres = (np.arange(n_side) - (n_side - 1) / 2) * o.pitch_um  # um from the beam centre
        m = s.samples_per_lenslet
        sub = ((np.arange(m) + 0.5) / m - 0.5) * o.pitch_um
        cy, cx = np.meshgrid(centres, centres, indexing="ij")
        sy = cy[:, :, None, None] + sub[None, None, :, None] + 0.0 * sub[None, None, None, :]
        sx = cx[:, :, None, None] + sub[None, None, None, :] + 0.0 * sub[None, None, :, None]
        amplitude = (np.hypot(sx, sy) <= radius_um).astype(np.float32)
        lit = amplitude.any(axis=(2, 3))  # lenslets with at least one illuminated sample
        self.n_side = n_side
        self.lenslet_rows, self.lenslet_cols = np.nonzero(lit)
        self.centres_um = np.stack([cy[lit], cx[lit]], axis=1)  # (L, 2): y, x from the beam centre
        self.sample_y, self.sample_x = sy[lit] / radius_um, sx[lit] / radius_um  # (L, m, m), beam radii
        self.amplitude = amplitude[lit]
        # camera pixels under each lenslet
        px = o.pixel_um
        self.window = math.ceil(o.pitch_um / px) + 1
        # m samples across a lenslet make the spot repeat every m lambda f / p: beyond the window, or the
        # frame shows ghost spots no lenslet array makes
        replica_px = m * o.wavelength_um * o.focal_mm * 1000.0 / o.pitch_um / px
        if replica_px < self.window / 2:
            raise ValueError(
                f"[sim.wfs] samples_per_lenslet {m} repeats each spot every {replica_px:.1f} px, inside its "
                f"{self.window} px lenslet: use at least {math.ceil(m * self.window / 2 / replica_px)}"
            )
        half = s.sensor_px / 2
        spot_unit = o.wavelength_um * o.focal_mm * 1000.0 / o.pitch_um  # lambda f / p in um
        starts, offsets = [], []
        for axis in (0, 1):
            centre_px = self.centres_um[:, axis] / px + half + s.beam_offset_px[axis]  # continuous pixel coordinate
            first = np.floor(centre_px - self.window / 2 + 0.5).astype(int)
            pix = first[:, None] + np.arange(self.window)[None, :]
            offsets.append((pix + 0.5 - centre_px[:, None]) * px / spot_unit)  # (L, w) in lambda f / p
            starts.append(pix)
        self.pixel_rows, self.pixel_cols = starts
        inside = [(p >= 0) & (p < s.sensor_px) for p in starts]
        self.pixel_rows = np.clip(self.pixel_rows, 0, s.sensor_px - 1)
        self.pixel_cols = np.clip(self.pixel_cols, 0, s.sensor_px - 1)
        self._valid = torch.as_tensor(inside[0][:, :, None] & inside[1][:, None, :], dtype=torch.float32)
        s_norm = (np.arange(m) + 0.5) / m - 0.5  # sample positions in lenslet widths
        my = np.exp(-2j * np.pi * offsets[0][:, :, None] * s_norm[None, None, :]) / m
        mx = np.exp(-2j * np.pi * offsets[1][:, :, None] * s_norm[None, None, :]) / m
        self._my = torch.as_tensor(my, dtype=torch.complex64)  # (L, w, m)
        self._mxt = torch.as_tensor(np.swapaxes(mx, 1, 2).copy(), dtype=torch.complex64)  # (L, m, w)
        pixel_area = (px / spot_unit) ** 2
        photons_per_lenslet = s.photons * o.pitch_um**2 / (math.pi * radius_um**2)
        self._scale = photons_per_lenslet * pixel_area
        idx = self.pixel_rows[:, :, None] * s.sensor_px + self.pixel_cols[:, None, :]
        self._index = torch.as_tensor(idx.reshape(-1))
        self._amp = torch.as_tensor(self.amplitude)
        self._frame = torch.zeros(s.sensor_px * s.sensor_px, dtype=torch.float32)

    @property
    def n_lenslets(self) -> int:
        return len(self.centres_um)

    def spot_positions_um(self) -> np.ndarray:
        """Geometric spot centres (y, x) on the sensor, um from its top-left corner, for a flat wavefront."""
        return self.centres_um + (self.s.sensor_px / 2 + np.asarray(self.s.beam_offset_px)) * self.optics.pixel_um

    def render(self, wavefront_waves: np.ndarray | torch.Tensor, exposure_scale: float = 1.0) -> torch.Tensor:
        """Photo-electrons (sensor_px, sensor_px) for the wavefront at the sample points (L, m, m)."""
        w = torch.as_tensor(wavefront_waves, dtype=torch.float32)
        field = torch.polar(self._amp, 2 * math.pi * w)
        spots = torch.bmm(torch.bmm(self._my, field), self._mxt)
        intensity = torch.view_as_real(spots).square().sum(-1).mul_(self._valid)
        self._frame.zero_()
        self._frame.index_add_(0, self._index, intensity.view(-1), alpha=self._scale * exposure_scale)
        return self._frame.view(self.s.sensor_px, self.s.sensor_px).clone()
