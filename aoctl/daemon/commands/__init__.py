"""The daemon's command handlers, by domain; each takes the service's parts and returns a result dict.

Handlers are thin: they check what the daemon's state allows (busy, not ready), then call the
loop, the devices, the state store or a job; protocol errors go back as ProtocolError.
"""

from __future__ import annotations

from dataclasses import dataclass

from aoctl.config import Config
from aoctl.control.loop import ClosedLoop
from aoctl.devices import Devices

from ..job_runner import JobRunner
from ..loop_runner import LoopRunner
from ..state import StateStore
from ..telemetry import Telemetry


@dataclass
class ServiceParts:
    """What every handler may use: the configuration, devices, loop and its runner, jobs, state."""

    config: Config
    devices: Devices
    state: StateStore
    telemetry: Telemetry
    loop: ClosedLoop
    runner: LoopRunner
    jobs: JobRunner
    started: float  # Unix time the service started
