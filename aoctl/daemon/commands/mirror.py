"""mirror.flat, mirror.safe, mirror.get."""

from __future__ import annotations

import numpy as np

from . import SystemParts


class MirrorCommands:
    def __init__(self, parts: SystemParts) -> None:
        self.p = parts

    def flat(self) -> dict:
        p = self.p
        p.jobs.refuse_while_running()
        p.runner.switch_off()
        n = p.devices.mirror.n_electrodes
        p.runner.with_devices(lambda: p.devices.channels.update({"loop": np.zeros(n), "calibration": np.zeros(n)}))
        return self.get()

    def safe(self, by: str = "") -> dict:
        """Ramp to safe now; during a job, cancel it and ramp as soon as it has ended.  Never refused,
        whoever holds control; who asked is logged."""
        p = self.p
        job = p.jobs.running()
        who = f" by {by}" if by else ""
        if job is not None:
            p.runner.switch_off()
            p.jobs.safe_when_done(job)
            p.telemetry.event(
                "mirror", f"safe state requested{who}: job {job.id} cancelled, ramping when it ends", by=by
            )
            return {"pending": True, "job": job.id}
        p.telemetry.event("mirror", f"safe state requested{who}", by=by)
        p.runner.switch_off()
        p.runner.thaw("mirror.safe")  # the emergency stop ends a shot's freeze too
        p.runner.with_devices(p.runner.go_safe)
        return {"pending": False} | self.get()

    def get(self) -> dict:
        ch = self.p.devices.channels
        applied = self.p.devices.mirror.last_applied
        return {
            "applied_v": None if applied is None else applied.tolist(),
            "state": "known" if applied is not None else "unknown",
            "channels": {name: ch.get(name).tolist() for name in ch.names},
        }
