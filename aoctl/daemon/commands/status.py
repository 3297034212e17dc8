"""status, the heartbeat and describe: answered from memory, never waiting for the devices."""

from __future__ import annotations

import os
import time
from typing import Any

from aoctl import __version__
from aoctl.core.optics.metrics import wavefront_rms

from .. import messages as msg
from ..topics import TOPIC_MODELS
from . import SystemParts


def _camera(camera) -> dict[str, Any]:
    """A camera's frame counts as its driver reports them (None: the driver does not count that)."""
    s = camera.status()
    return {"open": bool(s.get("open")), "frames": int(s.get("frames", 0)), "dropped": s.get("dropped"),
            "incomplete": s.get("incomplete"), "reopened": s.get("reopened")}  # fmt: skip


class StatusCommands:
    def __init__(self, parts: SystemParts) -> None:
        self.p = parts

    def status(self) -> dict[str, Any]:
        p = self.p
        job = p.jobs.running()
        shot = p.runner.shot
        mirror = p.devices.mirror
        applied = mirror.last_applied
        return {
            "daemon": {
                "version": __version__,
                "schema": msg.SCHEMA_VERSION,
                "pid": os.getpid(),
                "uptime_s": time.time() - p.started,
            },
            "loop": {
                **p.runner.stats(),
                "interaction_matrix": p.loop.control is not None,
                "modes_kept": None if p.loop.control is None else p.loop.control.modes_kept,
            },
            "mirror": {
                "electrodes": mirror.n_electrodes,
                "writes": mirror.writes,
                "state": "known" if applied is not None else "unknown",
                "unknown": mirror.unknown if applied is None else None,
                "max_abs_v": None if applied is None else float(abs(applied).max()),
                "safe_v": mirror.limits.safe_v,
                "controller": mirror.driver.safety_report(),
            },
            "simulated": list(p.devices.simulated),
            "reference": {
                "rms_waves": float(wavefront_rms(p.loop.reference)),
                "source": p.state.state.reference.source,
                "time": p.state.state.reference.time,
            },
            "strehl": self._strehl(),
            "job": None if job is None else {"job": job.id, "kind": job.kind, "progress": job.progress},
            "fault": p.runner.fault,
            "shot": None if shot is None else {"id": shot["id"], "remaining_s": max(0.0, shot["until"] - time.time())},
            "telemetry": {"sent": p.telemetry.sent, "dropped": p.telemetry.dropped},
            "cameras": {"wfs": _camera(p.devices.wfs_camera), "focal": _camera(p.devices.focal_camera)},
            "tiptilt": None if p.loop.tiptilt is None else p.loop.tiptilt.memory_status(),
        }

    def heartbeat(self) -> dict[str, Any]:
        p = self.p
        job = p.jobs.running()
        return {
            "uptime_s": time.time() - p.started,
            "loop_running": p.runner.running,
            "loop_thread_alive": p.runner.alive(),
            "mirror_state": "known" if p.devices.mirror.last_applied is not None else "unknown",
            "job": None if job is None else job.id,
            "fault": p.runner.fault,
        }

    def describe(self) -> dict:
        """What this daemon understands: a client checks it before sending a field or command it needs."""
        return {
            "version": __version__,
            "schema": msg.SCHEMA_VERSION,
            "commands": {name: (model.__doc__ or "").strip() for name, model in msg.COMMANDS.items()},
            "controlling": sorted(msg.CONTROLLING),
            "telemetry": {"topics": sorted(TOPIC_MODELS), "frame_topics": ["frame"]},
            "error_codes": list(msg.ERROR_CODES),
        }

    def _strehl(self) -> dict | None:
        """The latest calibration's Strehl estimate of the reference it left on the loop (measured afresh at its
        end; older records: its best iteration's), with its age: the number every client shows."""
        runs = self.p.state.state.calibrations
        if not runs or not runs[0].strehl:
            return None
        run = runs[0]
        fresh = run.final_strehl is not None
        return {
            "estimate": run.final_strehl if fresh else max(run.strehl),
            "uncertainty": run.final_strehl_uncertainty if fresh else None,
            "time": run.time,
            "age_s": time.time() - run.time,
            "job": run.job,
            "run_dir": run.run_dir,
        }
