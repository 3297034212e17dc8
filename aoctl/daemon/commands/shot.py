"""shot.freeze, shot.release: the mirror held at its voltages while a shot fires, then the loop resumed.

At a laser facility the loop must not move the mirror while the shot fires, and the sensors may be
blinded by it. A freeze pauses the loop and refuses every job and every command that would move the
mirror for its window (mirror.safe still works, and ends it); the HV heartbeat goes on, vouched for
by the loop thread, so the controller's watchdog does not take the mirror meanwhile. The shot, the
voltages it froze and how it ended are recorded in state.json. None of the drivers here has a
hardware trigger input; a facility's timing system sends shot.freeze (or writes the bridges' PV or
Tango command) ahead of the shot.
"""

from __future__ import annotations

import time

from .. import messages as msg
from ..messages import ProtocolError
from ..state import ShotRecord
from . import SystemParts


class ShotCommands:
    def __init__(self, parts: SystemParts) -> None:
        self.p = parts
        parts.runner.on_thaw = self._thawed

    def freeze(self, shot_id: str, window_s: float, client: str | None = None) -> dict:
        p = self.p
        job = p.jobs.running()
        if job is not None:
            raise ProtocolError(
                msg.BUSY,
                f"job {job.id} ({job.kind}) is running: a shot now would corrupt what it measures; "
                "wait for it or cancel it first",
            )
        if p.runner.shot is not None:
            raise ProtocolError(msg.BUSY, f"the mirror is already frozen for shot {p.runner.shot['id']}")
        applied = p.devices.mirror.last_applied
        record = ShotRecord(
            id=shot_id,
            time=time.time(),
            window_s=float(window_s),
            client=client,
            loop_running=p.runner.running,
            applied_v=None if applied is None else [float(v) for v in applied],
            reference=[float(c) for c in p.loop.reference],
        )
        p.state.add_shot(record)  # saved before the reply, as every change
        p.runner.freeze(shot_id, window_s)
        held = "unknown voltages" if applied is None else f"max |V| {abs(applied).max():.0f} V"
        p.telemetry.event("shot", f"shot {shot_id}: mirror frozen ({held}) for {window_s:g} s", shot=shot_id)
        return record.model_dump()

    def release(self) -> dict:
        shot = self.p.runner.thaw("shot.release")
        if shot is None:
            raise ProtocolError(msg.NOT_FOUND, "the mirror is not frozen for a shot")
        return {"shot": shot["id"], "running": self.p.runner.running}

    def _thawed(self, shot: dict, why: str) -> None:
        """The loop thread (window over) or a command (release, mirror.safe) ended the freeze."""
        p = self.p
        p.state.end_shot(shot["id"], time.time(), why)
        resumed = "; the loop runs again" if p.runner.running else ""
        p.telemetry.event("shot", f"shot {shot['id']}: freeze ended ({why}){resumed}", shot=shot["id"])
