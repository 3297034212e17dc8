"""loop.start, loop.stop, loop.gain, telemetry.frames."""

from __future__ import annotations

from .. import messages as msg
from ..messages import ProtocolError
from . import SystemParts, need_interaction


class LoopCommands:
    def __init__(self, parts: SystemParts) -> None:
        self.p = parts

    def start(self) -> dict:
        p = self.p
        need_interaction(p)
        if not p.runner.running:
            p.runner.switch_on()
        return {"running": True}

    def stop(self) -> dict:
        self.p.jobs.refuse_while_running()  # a job runs the loop its own way; mirror.safe is never refused
        self.p.runner.switch_off()
        return {"running": False}

    def gain(self, gain: float, leak: float | None) -> dict:
        self.p.jobs.refuse_while_running()
        loop = self.p.loop
        try:
            loop.set_gain(gain, leak)
        except ValueError as e:
            raise ProtocolError(msg.OUT_OF_RANGE, str(e).splitlines()[0]) from None
        return {"gain": loop.config.gain, "leak": loop.config.leak}

    def frames(self, every: int, binning: int) -> dict:
        """WFS frames on the frame socket every `every` loop steps (0: off), binned."""
        self.p.runner.frames = (every, binning)
        return {"wfs_every": every, "binning": binning}
