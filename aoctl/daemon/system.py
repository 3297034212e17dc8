"""The AO system: devices, loop, jobs and state behind the daemon's commands, from any thread.

Threads: the loop runner's thread steps the closed loop while it runs (loop_runner.py); a
job thread runs one long operation at a time (job_runner.py); the command thread calls the
handlers (commands/).  Whoever touches the hardware holds the runner's lock; while a job
holds it, commands that need the devices answer "busy" at once, and `status` never waits.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from aoctl.config import Config
from aoctl.core.errors import InputError
from aoctl.devices import Devices
from aoctl.session import build_loop

from .commands import SystemParts
from .commands.calibration import CalibrationCommands
from .commands.loop import LoopCommands
from .commands.mirror import MirrorCommands
from .commands.reference import ReferenceCommands
from .commands.shot import ShotCommands
from .commands.status import StatusCommands
from .commands.wfs import WfsCommands
from .job_runner import JobRunner
from .jobs import JobTable
from .loop_runner import LoopRunner
from .state import StateStore
from .telemetry import Telemetry

LOOP_JOBS = ("calibrate", "diversity.acquire")  # jobs that step the loop themselves

log = logging.getLogger("aoctl.daemon")


class AOSystem:
    """Builds the loop from the devices, restores the saved state onto it, and starts the loop thread."""

    def __init__(self, config: Config, devices: Devices, state: StateStore, telemetry: Telemetry) -> None:
        self.config, self.devices, self.state, self.telemetry = config, devices, state, telemetry
        self.loop = build_loop(devices, config)
        self.jobs = JobTable()
        self.runner = LoopRunner(
            self.loop,
            devices,
            telemetry,
            config.daemon.telemetry_rate_hz,
            lambda: self.jobs.running() is not None,
            self._loop_driven_by,
        )
        self.job_runner = JobRunner(self.jobs, self.runner, telemetry)
        parts = SystemParts(config, devices, state, telemetry, self.loop, self.runner, self.job_runner, time.time())
        self.status = StatusCommands(parts)
        self.loop_commands = LoopCommands(parts)
        self.mirror = MirrorCommands(parts)
        self.wfs = WfsCommands(parts)
        self.reference = ReferenceCommands(parts)
        self.calibration = CalibrationCommands(parts, self.reference)
        self.shot = ShotCommands(parts)
        self._restore()
        self.runner.start_thread()

    def _restore(self) -> None:
        """The saved reference and interaction matrix onto the loop (a matrix of other shape is left out)."""
        ref = self.state.state.reference.coefficients
        if len(ref) > self.loop.modal.n_modes:
            raise InputError(
                f"{self.state.state_file}: the saved reference has {len(ref)} modes, the loop holds "
                f"{self.loop.modal.n_modes} ([loop] reference_modes)"
            )
        beyond = self.loop.out_of_range(np.asarray(ref, float))
        if beyond is not None:
            raise InputError(f"{self.state.state_file}: {beyond}; move it away to start without it")
        self.loop.set_reference(np.asarray(ref, float))
        m = self.state.matrices
        if m is None:
            return
        expected = (2 * self.loop.wfs.sub.count, self.devices.mirror.n_electrodes)
        if m.interaction.shape != expected:
            self.telemetry.event(
                "state",
                f"saved interaction matrix {m.interaction.shape} does not fit this WFS and mirror {expected}; "
                "measure it again",
                "warning",
            )
            return
        self.loop.interaction = m.interaction
        self.loop.interaction_noise = m.noise
        self._restore_tiptilt(m.tiptilt)
        self.loop.update_control()
        log.info("restored the interaction matrix of %s", time.ctime(m.time))

    def _restore_tiptilt(self, saved: np.ndarray | None) -> None:
        """The mount's saved interaction onto the servo; without it (or without a mount) the mirror holds the
        tilt, and an event says so where that changed."""
        servo = self.loop.tiptilt
        if servo is None:
            if saved is not None:
                self.telemetry.event(
                    "state", "the saved matrices hold a tip/tilt mount's, and no [tiptilt] mount is configured: "
                    "the mirror holds the tilt; measure the interaction matrix again", "warning",
                )  # fmt: skip
            return
        if saved is None:
            self.telemetry.event(
                "state", "the tip/tilt mount's interaction is not in the saved matrices: the mirror holds the tilt "
                "until the interaction matrix is measured again (interaction.measure)", "warning",
            )  # fmt: skip
            return
        try:
            servo.set_interaction(saved)
        except ValueError as e:
            self.telemetry.event("state", f"saved tip/tilt interaction unusable ({e}); measure it again", "warning")

    def _loop_driven_by(self) -> str | None:
        """The running job that closes the loop with steps of its own (an interaction matrix pokes instead)."""
        job = self.jobs.running()
        return job.kind if job is not None and job.kind in LOOP_JOBS else None

    def close(self) -> None:
        """Stop the loop and any job (cancelled), wait for them; the devices are closed by their owner."""
        self.job_runner.cancel_running()
        self.runner.close()
        with self.runner.hardware:  # a cancelled job has given the devices back
            pass

    def alive(self, stale_s: float = 5.0) -> bool:
        """The loop thread is running and not stuck."""
        return self.runner.alive(stale_s)

    def publish_heartbeat(self) -> None:
        self.telemetry.publish("heartbeat", self.status.heartbeat())
