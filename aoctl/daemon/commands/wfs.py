"""wfs.slopes, wfs.wavefront: read-only, never busy."""

from __future__ import annotations

from aoctl.control.wfs import Measurement
from aoctl.core.optics.metrics import wavefront_rms

from . import SystemParts


class WfsCommands:
    def __init__(self, parts: SystemParts) -> None:
        self.p = parts
        self._measured: Measurement | None = None  # the latest measurement these commands took themselves

    def _measurement(self) -> Measurement:
        """The latest WFS measurement: the running loop's, or during a job its last one (read-only
        commands are never busy), or else a fresh frame."""
        p = self.p
        latest = p.loop.last if p.loop.last is not None else self._measured
        if (p.runner.running or p.jobs.running() is not None) and latest is not None:
            return latest
        p.jobs.refuse_while_running()  # a job without a measurement yet: its frames are its own
        self._measured = p.runner.with_devices(p.loop.measure)
        return self._measured

    def slopes(self) -> dict:
        """Slopes (px) along rows and columns per subaperture, their validity, and the reference's."""
        m = self._measurement()
        r = self.p.loop.reference_slopes()
        n = len(r) // 2
        at = self.p.loop.wfs.sub.reference_px
        return {
            "slopes_row_px": m.slopes_px[:, 0].tolist(),
            "slopes_col_px": m.slopes_px[:, 1].tolist(),
            "valid": m.valid.tolist(),
            "reference_row_px": r[:n].tolist(),
            "reference_col_px": r[n:].tolist(),
            "spot_row_px": at[:, 0].tolist(),
            "spot_col_px": at[:, 1].tolist(),
        }

    def wavefront(self) -> dict:
        """The measured wavefront (Noll, waves, piston 0) and its difference from the reference."""
        m = self._measurement()
        slopes, valid = m.stacked()
        coefficients = self.p.loop.modal.fit(slopes, valid)
        coefficients[:1] = 0.0
        error = coefficients - self.p.loop.reference
        return {
            "coefficients": coefficients.tolist(),
            "error_coefficients": error.tolist(),
            "error_rms_waves": float(wavefront_rms(error)),
            "valid_subapertures": int(m.valid.sum()),
        }
