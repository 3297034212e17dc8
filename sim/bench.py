"""The simulated bench: one optical model behind the driver interfaces (sim/devices.py).

Light path (docs/conventions.md): the beam takes a common-path aberration (static plus a slow
drift), reflects off the bimorph DM (wavefront = 2 x surface / lambda), then splits: the
Shack-Hartmann WFS sees common + DM; the focal CCD sees common + DM + NCPA.  The truth
(NCPA, residual wavefront, Strehl) is read from this object, never through the drivers.

Time: with timing.realtime the clock is the wall clock and devices sleep to their frame
rates; otherwise a simulated clock advances by one frame period per frame and by the
settling time per mirror command, and nothing sleeps.  Random draws come from one seed.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import torch

from aoctl.control.constrained_fit import constrained_lstsq
from aoctl.core.optics.metrics import interpolated_peak
from aoctl.core.optics.propagation import Propagator
from aoctl.core.optics.pupil import Pupil, PupilSpec
from aoctl.core.optics.zernike import fit_zernike, zernike_basis
from calibration.protocol import sample_coefficients
from drivers.mirror import ElectrodeLayout
from drivers.wfs_geometry import WfsGeometry

from .bimorph import BimorphMirror
from .settings import BenchSettings
from .shack_hartmann import ShackHartmannRenderer

DRIFT_MODES = range(3, 10)  # Noll 4..10, 0-based
TRUTH_PIXEL_SCALE = 0.25  # lambda F/D per pixel of the truth's focal plane: band-limited, its peak interpolates
TRUTH_FIELD_PX = 64  # pixels across it: +- 8 lambda F/D about the axis


def _protocol_like(n_modes: int, rms: float, rng: np.random.Generator) -> np.ndarray:
    """Noll coefficients 1..n of the paper protocol's shape (calibration.protocol), scaled to `rms` waves."""
    c = sample_coefficients(n_modes, 1, rng, scale=1.0)[0]
    norm = np.sqrt(np.sum(c**2))
    return c * (rms / norm if norm > 0 else 0.0)


class Faults:
    """Faults to inject, each armed for a count of events; consumed by the simulated devices."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.camera_timeouts: dict[str, int] = {}
        self.mirror_naks_after: int | None = None
        self.mirror_disconnect_after: int | None = None
        self.saturate: dict[str, float] = {}
        self.unplugged: set[str] = set()  # devices ("wfs", "focal", "tiptilt") off their bus until plugged back

    def camera_timeout(self, camera: str, frames: int = 1) -> None:
        with self._lock:
            self.camera_timeouts[camera] = self.camera_timeouts.get(camera, 0) + frames

    def take_camera_timeout(self, camera: str) -> bool:
        with self._lock:
            left = self.camera_timeouts.get(camera, 0)
            if left:
                self.camera_timeouts[camera] = left - 1
            return bool(left)


class SimulatedBench:
    """The bench's optics, mirror state and clock; devices come from `sim.devices`."""

    def __init__(
        self,
        settings: BenchSettings | None = None,
        layout: ElectrodeLayout | None = None,
        wfs: WfsGeometry | None = None,
    ) -> None:
        self.settings = s = settings or BenchSettings()
        self.wfs_geometry = wfs or WfsGeometry()  # [wfs]: the optics the loop assumes are the ones simulated
        self.layout = layout or ElectrodeLayout()
        self._lock = threading.RLock()
        self.rng = np.random.default_rng(np.random.SeedSequence([s.seed, 1]))
        self.noise_rng = torch.Generator().manual_seed(int(np.random.SeedSequence([s.seed, 2]).generate_state(1)[0]))
        ab = s.aberrations
        self.common_static = _protocol_like(ab.common_modes, ab.common_rms_waves, self.rng)
        self.ncpa = _protocol_like(ab.ncpa_modes, ab.ncpa_rms_waves, self.rng)
        self._drift_phase = self.rng.uniform(0, 2 * np.pi, len(DRIFT_MODES))
        self._drift_amp = _protocol_like(max(DRIFT_MODES) + 1, ab.drift_rms_waves, self.rng)[list(DRIFT_MODES)]
        self.dm = BimorphMirror(s.mirror, self.layout)
        self.volts = np.zeros(self.dm.n_electrodes)
        self.mount_urad = np.zeros(2)  # where the tip/tilt mount stands (sim.devices.SimTipTiltMount), urad
        self._t_sim = 0.0
        self._t0 = time.monotonic()
        self.faults = Faults()
        self._build_wfs()
        self._build_focal()

    # --- geometry ----------------------------------------------------------------------
    @property
    def aperture_radius_mm(self) -> float:
        return self.layout.aperture_diameter_mm / 2

    @property
    def n_modes(self) -> int:
        return max(self.settings.aberrations.common_modes, self.settings.aberrations.ncpa_modes)

    def _wavefront_per_volt(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """DM wavefront (waves per volt) at pupil points (beam radii): reflection doubles the surface."""
        r = self.aperture_radius_mm
        return 2.0 * self.dm.sample(x * r, y * r) / self.wfs_geometry.wavelength_um

    def _build_wfs(self) -> None:
        self.wfs = ShackHartmannRenderer(self.wfs_geometry, self.settings.wfs)
        x, y = self.wfs.sample_x, self.wfs.sample_y
        dm = self._wavefront_per_volt(x, y).reshape(self.dm.n_electrodes, -1).T  # (P, E)
        zern = zernike_basis(self.n_modes, x, y).reshape(self.n_modes, -1).T  # (P, Z)
        # one float32 matrix: [Zernike modes | electrodes] -> wavefront at every lenslet sample
        self._wfs_matrix = torch.as_tensor(np.concatenate([zern, dm], axis=1), dtype=torch.float32)

    def _build_focal(self) -> None:
        f = self.settings.focal
        self.pupil = Pupil(PupilSpec(n_pixels=f.pupil_pixels))
        # a camera turned or mirrored sees the image of the wavefront turned or mirrored the same way: the
        # focal path's wavefront is sampled at M^-1 (x, y), M = rotation x flip in (x = col, y = row)
        t = np.deg2rad(f.rotation_deg)
        flip = np.diag([-1.0, 1.0]) if f.flip_x else np.eye(2)
        m_inv = np.linalg.inv(np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]) @ flip)
        x = m_inv[0, 0] * self.pupil.x + m_inv[0, 1] * self.pupil.y
        y = m_inv[1, 0] * self.pupil.x + m_inv[1, 1] * self.pupil.y
        dy, dx = f.axis_offset_px  # the optical axis off pixel (H // 2, W // 2): a tilt of the camera's own
        self._axis_tilt = (dx * f.pixel_scale / 2) * self.pupil.x + (dy * f.pixel_scale / 2) * self.pupil.y
        ox, oy = f.mirror_offset
        self._focal_dm = self._wavefront_per_volt(x * f.mirror_scale + ox, y * f.mirror_scale + oy)  # (E, N, N)
        self._focal_zernike = zernike_basis(self.n_modes, x, y)  # (Z, N, N), in the camera's frame
        self._pupil_tilt = self.pupil.basis(3)  # piston, tip, tilt on the grid itself
        self.propagator = Propagator(f.pupil_pixels, (f.size, f.size), f.pixel_scale)
        self._amp = torch.as_tensor(self.pupil.amplitude, dtype=torch.float32)
        self._energy = float(np.sum(self.pupil.amplitude**2))
        # the truth's own focal plane, sampled finely enough (TRUTH_PIXEL_SCALE) for its peak to be found between
        # pixels whatever the camera's sampling; tip/tilt are fitted out first, so the peak lies near the axis
        self._truth_propagator = Propagator(f.pupil_pixels, (TRUTH_FIELD_PX, TRUTH_FIELD_PX), TRUTH_PIXEL_SCALE,
                                            dtype=torch.float64)  # fmt: skip
        self._truth_amp = torch.as_tensor(self.pupil.amplitude, dtype=torch.float64)
        self._unaberrated_peak = self._peak(np.zeros_like(self.pupil.amplitude))

    # --- time --------------------------------------------------------------------------
    def now(self) -> float:
        """Bench time in seconds."""
        with self._lock:
            return time.monotonic() - self._t0 if self.settings.timing.realtime else self._t_sim

    def advance(self, seconds: float) -> None:
        """Let `seconds` pass: simulated clock forward, or a real sleep in real-time mode."""
        if seconds <= 0:
            return
        if self.settings.timing.realtime:
            time.sleep(seconds)
        else:
            with self._lock:
                self._t_sim += seconds

    # --- state -------------------------------------------------------------------------
    def set_volts(self, volts: np.ndarray) -> None:
        with self._lock:
            self.volts = np.array(volts, float)
        self.advance(self.settings.timing.dm_settle_s)

    def common_coefficients(self, t_s: float | None = None) -> np.ndarray:
        """Noll coefficients (waves) of the common-path aberration at time t (static + drift)."""
        t = self.now() if t_s is None else t_s
        c = np.zeros(self.n_modes)
        c[: len(self.common_static)] = self.common_static
        period = self.settings.aberrations.drift_period_s
        idx = list(DRIFT_MODES)
        c[idx] += self._drift_amp * np.sin(2 * np.pi * t / period + self._drift_phase)
        return c

    def set_mount(self, position_urad: np.ndarray) -> None:
        with self._lock:
            self.mount_urad = np.array(position_urad, float)
        self.advance(self.settings.mount.settle_s)

    def mount_coefficients(self) -> np.ndarray:
        """Noll coefficients (waves) the tip/tilt mount puts on both paths: tip and tilt only."""
        m = self.settings.mount
        t = np.deg2rad(m.rotation_deg)
        c = np.zeros(self.n_modes)
        c[1:3] = m.waves_per_urad * (np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]) @ self.mount_urad)
        return c

    def ncpa_coefficients(self) -> np.ndarray:
        c = np.zeros(self.n_modes)
        c[: len(self.ncpa)] = self.ncpa
        return c

    def _effective_volts(self) -> np.ndarray:
        return self.dm.effective_volts(self.volts, self.now())

    # --- truth -------------------------------------------------------------------------
    def wfs_wavefront(self) -> np.ndarray:
        """What the WFS sees at its sample points (L, m, m), waves."""
        state = np.concatenate([self.common_coefficients() + self.mount_coefficients(), self._effective_volts()])
        w = self._wfs_matrix @ torch.as_tensor(state, dtype=torch.float32)
        return w.view(self.wfs.sample_x.shape)

    def focus_wavefront(self, jitter: bool = False) -> np.ndarray:
        """The focus path's wavefront (N, N) in waves on the focal pupil grid: common + DM + NCPA."""
        c = self.common_coefficients() + self.mount_coefficients() + self.ncpa_coefficients()
        w = np.tensordot(c, self._focal_zernike, 1) + np.tensordot(self._effective_volts(), self._focal_dm, 1)
        j = self.settings.focal.jitter_lambda_d
        if jitter and j > 0:  # pointing jitter: a wavefront a * x (x in pupil radii) moves the spot 2a lambda/D
            sx, sy = self.noise_rng_normal(2) * j
            w = w + (sx / 2) * self.pupil.x + (sy / 2) * self.pupil.y
        return w * self.pupil.mask

    def noise_rng_normal(self, n: int) -> np.ndarray:
        return torch.randn(n, generator=self.noise_rng, dtype=torch.float64).numpy()

    def _without_tilt(self, w: np.ndarray) -> np.ndarray:
        """Wavefront map w (waves) on the focal pupil with piston and tip/tilt fitted out."""
        c = fit_zernike(w, self.pupil.mask, 3, self.pupil.x, self.pupil.y)
        return w - np.tensordot(c, self._pupil_tilt, 1)

    def _peak(self, w: np.ndarray) -> float:
        """The highest focal intensity of wavefront map w (waves), wherever it lies (arbitrary units)."""
        field = self._truth_propagator(torch.polar(self._truth_amp, 2 * math.pi * torch.as_tensor(w)))
        return interpolated_peak((field.real**2 + field.imag**2).numpy())[0]

    def _strehl(self, w: np.ndarray) -> float:
        """Strehl ratio of wavefront map w (waves) on the focal pupil: its focal spot's peak, wherever it lies,
        against the unaberrated peak.  Not the on-axis intensity with the Zernike tilt removed, which an
        aberrated spot's peak exceeds (by 2 % at a Strehl of 0.4 on this bench, 39 % at 0.16)."""
        return self._peak(self._without_tilt(w)) / self._unaberrated_peak

    def true_strehl(self) -> float:
        """Strehl ratio of the focus path: the peak of its focal spot wherever it lands, against the unaberrated
        peak (what a camera's peak measures; the beam's wander left out)."""
        return self._strehl(self.focus_wavefront())

    # --- rendering ---------------------------------------------------------------------
    def wfs_electrons(self, exposure_s: float) -> torch.Tensor:
        """Noiseless Shack-Hartmann frame (photo-electrons) for this exposure."""
        return self.wfs.render(self.wfs_wavefront(), exposure_scale=exposure_s / 1e-3)

    def focal_electrons(self, exposure_s: float) -> torch.Tensor:
        """Noiseless focal frame (photo-electrons) for this exposure, with jitter if configured."""
        f = self.settings.focal
        w = torch.as_tensor(self.focus_wavefront(jitter=True) + self._axis_tilt, dtype=torch.float32)
        field = self.propagator(torch.polar(self._amp, 2 * math.pi * w))
        n = f.pupil_pixels
        photons = f.photons * exposure_s / 1e-3
        # Parseval for the unnormalised MFT: total power over the plane = energy * n^2 / scale^2
        scale = photons * f.pixel_scale**2 / (n**2 * self._energy)
        return (field.real**2 + field.imag**2) * scale

    def expose(
        self,
        electrons: torch.Tensor,
        read_noise_e: float,
        background_e: float,
        e_per_adu: float,
        bit_depth: int,
        poisson: bool,
        bias_adu: float = 0.0,
    ) -> np.ndarray:
        """Camera: photon noise (Poisson, or its normal limit), background, read noise, ADC at `e_per_adu`
        electrons per ADU with an offset of `bias_adu`, clipping."""
        e = electrons + background_e
        if poisson:
            e = torch.poisson(e, generator=self.noise_rng)
            if read_noise_e > 0:
                e.add_(torch.randn(e.shape, generator=self.noise_rng), alpha=read_noise_e)
        else:  # normal limit of photon + read noise in one draw: a few ms on a megapixel frame
            sigma = e.add(read_noise_e**2).sqrt_()
            e.add_(torch.randn(e.shape, generator=self.noise_rng).mul_(sigma))
        full = 2**bit_depth - 1
        adu = e.mul_(1.0 / e_per_adu).add_(0.5 + bias_adu).clamp_(0, full)  # then truncation: round half up
        if bit_depth <= 15:  # fits int16: reinterpret, no second pass
            return adu.to(torch.int16).numpy().view(np.uint16)
        return adu.to(torch.int32).numpy().astype(np.uint16)

    # --- what calibration can reach -----------------------------------------------------
    def fitting_limit_strehl(self, limits=None, neighbours=None, *, hold_pointing: bool = False) -> float:
        """drivers.truth.BenchTruth: the Strehl of `fitting_limit` (common path included)."""
        return self.fitting_limit(limits=limits, neighbours=neighbours, hold_pointing=hold_pointing)[1]

    def fitting_limit(
        self,
        include_common: bool = True,
        limits=None,
        neighbours: np.ndarray | None = None,
        hold_pointing: bool = False,
    ) -> tuple[np.ndarray, float]:
        """Volts that best flatten the focus path (least squares of the influence functions), and its Strehl.

        The loop corrects the common path with the same mirror, so by default the fit is to
        common + NCPA (what the focus can reach); include_common=False fits the NCPA alone.
        With `limits` (drivers.safety_limits.SafetyLimits) and the electrode `neighbours` the fit
        stays within them: what the mirror can really reach.  Piston costs nothing and is fitted
        out; so is tip/tilt unless `hold_pointing` (the focal spot may move), while with it the
        fit must also keep the spot where it is, which costs volts where the mirror is at its limits.
        """
        m = self.pupil.mask
        c = self.ncpa_coefficients() + (self.common_coefficients() if include_common else 0.0)
        # what costs no Strehl is fitted out of both sides, so no volts are spent on it
        ptt = np.linalg.qr(self._focal_zernike[: 1 if hold_pointing else 3, m].T)[0]  # (P, 1 or 3) orthonormal
        a = self._focal_dm[:, m].T  # (P, E)
        a = a - ptt @ (ptt.T @ a)
        target = -np.tensordot(c, self._focal_zernike, 1)[m]
        target = target - ptt @ (ptt.T @ target)
        v, *_ = np.linalg.lstsq(a, target, rcond=None)
        if limits is not None:
            nb = np.zeros((0, 2), int) if neighbours is None else np.asarray(neighbours)
            v = constrained_lstsq(a, target, limits, nb, start=v, iterations=3000)
        w = np.zeros(m.shape)
        w[m] = a @ v - target
        strehl = self._strehl(w)
        return v, strehl
