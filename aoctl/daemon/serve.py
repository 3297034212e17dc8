"""`aoctl serve`: the state lock, state, devices, telemetry, AO system and command socket; run; shut down.

Shutdown (SIGTERM, SIGINT or the "shutdown" command): the loop and any job stop, the
mirror ramps to its safe state as the devices close, the sockets close, the lock goes.
Every state change was saved when it was made, so nothing is left to flush.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from pathlib import Path

import zmq

from aoctl.config import Config
from aoctl.core.errors import InputError
from aoctl.devices import open_devices
from aoctl.lock import FileLock

from .security import ServerSecurity
from .server import CommandServer
from .state import StateStore
from .system import AOSystem
from .systemd import notify, under_journal
from .telemetry import Telemetry

log = logging.getLogger("aoctl.serve")

_SYSLOG_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}


class _JournalFormatter(logging.Formatter):
    """ "<priority>name: message", which journald files under the right level; it adds the time itself."""

    def format(self, record: logging.LogRecord) -> str:
        return f"<{_SYSLOG_PRIORITY.get(record.levelno, 6)}>{record.name}: {record.getMessage()}" + (
            "\n" + self.formatException(record.exc_info) if record.exc_info else ""
        )


def setup_logging(level: int = logging.INFO) -> None:
    handler = logging.StreamHandler(sys.stderr)
    if under_journal():
        handler.setFormatter(_JournalFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)


def serve(config: Config, on_ready=None) -> int:
    """Run the daemon until shutdown; 0 on a clean stop.  Startup problems are InputError (one line)."""
    d = config.daemon
    server: CommandServer | None = None

    def stop(signum, frame) -> None:
        log.info("signal %s: shutting down", signal.Signals(signum).name)
        if server is not None:
            server.shutdown_requested = True

    def reload(signum, frame) -> None:
        log.info("SIGHUP: reading authorized_clients again")
        if server is not None:
            server.reload_requested = True

    in_main = threading.current_thread() is threading.main_thread()  # tests may run it in a thread
    previous = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)} if in_main else {}
    if in_main:
        previous[signal.SIGHUP] = signal.signal(signal.SIGHUP, reload)
    context = zmq.Context()
    security = None
    try:
        state_lock = Path(d.state_dir).expanduser() / "daemon.lock"  # one daemon per state; devices claim themselves
        with FileLock(state_lock, "serves this state directory"):
            state = StateStore(d.state_dir, d.history_limit).load()
            security = ServerSecurity(context, d, [d.command_endpoint, d.telemetry_endpoint, d.frame_endpoint])
            telemetry = Telemetry(context, d.telemetry_endpoint, security.configure, frame_endpoint=d.frame_endpoint)
            try:
                with open_devices(config) as devices:
                    system = AOSystem(config, devices, state, telemetry)
                    try:
                        server = _bind(
                            lambda: CommandServer(context, d.command_endpoint, system, d, security),
                            d.command_endpoint,
                        )

                        def ready() -> None:
                            log.info(
                                "ready: commands on %s, telemetry on %s, state in %s",
                                server.endpoint,
                                telemetry.endpoint,
                                state.dir,
                            )
                            notify("READY=1", f"STATUS=serving on {server.endpoint}")
                            sims = list(devices.simulated)
                            mixed = 0 < len(sims) < 3
                            telemetry.event(
                                "daemon",
                                f"started with simulated {', '.join(sims)} beside real devices" if mixed else "started",
                                "warning" if mixed else "info",
                                endpoint=server.endpoint,
                                simulated=sims,
                                controller=devices.mirror.driver.safety_report(),
                            )
                            if on_ready is not None:
                                on_ready(server, telemetry)

                        server.serve_forever(ready)
                        notify("STOPPING=1")
                        log.info("stopping: loop and jobs first, then the mirror to its safe state")
                        telemetry.event("daemon", "stopping")
                    finally:
                        system.close()
                        if server is not None:
                            server.close()
                log.info("mirror safe, devices closed")
            finally:
                telemetry.close()
    finally:
        if security is not None:
            security.stop()
        context.term()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0


def _bind(make, endpoint: str):
    try:
        return make()
    except zmq.ZMQError as e:
        raise InputError(f"cannot bind {endpoint}: {e}") from None
