"""The daemon's command handlers, by domain; each takes the AO system's parts and returns a result dict.

Handlers are thin: they check what the daemon's state allows (busy, not ready), then call the
loop, the devices, the state store or a job; protocol errors go back as ProtocolError.
"""

from __future__ import annotations

from dataclasses import dataclass

from aoctl.config import Config
from aoctl.control.loop import ClosedLoop
from aoctl.devices import Devices

from .. import messages as msg
from ..job_runner import JobRunner
from ..loop_runner import LoopRunner
from ..messages import ProtocolError
from ..state import StateStore
from ..telemetry import Telemetry


@dataclass
class SystemParts:
    """What every handler may use: the configuration, devices, loop and its runner, jobs, state."""

    config: Config
    devices: Devices
    state: StateStore
    telemetry: Telemetry
    loop: ClosedLoop
    runner: LoopRunner
    jobs: JobRunner
    started: float  # Unix time the daemon started


def need_interaction(parts: SystemParts) -> None:
    """`busy` while a job runs (it may be the first matrix), else `not_ready` without an interaction matrix."""
    parts.jobs.refuse_while_running()
    if parts.loop.control is None:
        raise ProtocolError(msg.NOT_READY, "no interaction matrix: run interaction.measure first")
