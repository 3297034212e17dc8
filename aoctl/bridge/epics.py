"""An EPICS Channel Access IOC in front of the daemon (`aoctl bridge epics`), with caproto.

The IOC is a client of `aoctl serve` like any other: status is polled into PVs (with alarm
severities: the mirror's state unknown or a fault is a MAJOR alarm, a daemon that does not
answer makes every status PV INVALID with a COMM alarm), telemetry events update PVs as they
come (EVENT, HEARTBEAT), and writes to the command PVs send the daemon's commands (LOOP:START,
LOOP:STOP, LOOP:GAIN, MIRROR:SAFE, INTERACTION:MEASURE, CALIBRATE, JOB:CANCEL).  A refused
command answers the put with an error and leaves its reason in CMD:ERROR.  Ports and
interfaces come from the usual EPICS variables (EPICS_CA_SERVER_PORT, EPICS_CAS_INTF_ADDR_LIST).

Optional: pip install 'aoctl[epics]'.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from typing import Any

from caproto import AlarmSeverity, AlarmStatus, ChannelType
from caproto.server import PVGroup, pvproperty

from aoctl.daemon.client import DaemonClient, DaemonError, DaemonUnavailable, subscribe
from aoctl.daemon.settings import DaemonSettings

log = logging.getLogger("aoctl.bridge")

STATUS_PERIOD_S = 0.5  # how often status is polled into the PVs
STRING = {"dtype": ChannelType.STRING, "value": ""}  # up to 39 characters
TEXT = {"dtype": ChannelType.CHAR, "max_length": 256, "report_as_string": True, "value": ""}  # longer text


class DaemonIOC(PVGroup):
    """The daemon's status as PVs, its commands as writable PVs."""

    CONNECTED = pvproperty(value=0, read_only=True, doc="1 while the daemon answers status")
    HEARTBEAT = pvproperty(value=0, read_only=True, doc="seq of the daemon's last heartbeat")
    EVENT = pvproperty(read_only=True, doc="the daemon's last event", **TEXT)

    LOOP_RUNNING = pvproperty(name="LOOP:RUNNING", value=0, read_only=True)
    LOOP_STEPS = pvproperty(name="LOOP:STEPS", value=0, read_only=True)
    LOOP_RMS_PX = pvproperty(name="LOOP:RMS_PX", value=0.0, read_only=True, units="px", precision=4)
    LOOP_RMS_WAVES = pvproperty(name="LOOP:RMS_WAVES", value=0.0, read_only=True, units="waves", precision=4)
    LOOP_RATE_HZ = pvproperty(name="LOOP:RATE_HZ", value=0.0, read_only=True, units="Hz", precision=1)
    LOOP_SATURATIONS = pvproperty(name="LOOP:SATURATIONS", value=0, read_only=True)
    LOOP_GAIN_RBV = pvproperty(name="LOOP:GAIN_RBV", value=0.0, read_only=True, precision=3)
    STREHL = pvproperty(value=0.0, read_only=True, precision=3, doc="latest calibration's best estimate")
    STREHL_AGE_S = pvproperty(name="STREHL:AGE_S", value=0.0, read_only=True, units="s", precision=0)
    MIRROR_STATE = pvproperty(name="MIRROR:STATE", read_only=True, **STRING)
    MIRROR_MAX_V = pvproperty(name="MIRROR:MAX_V", value=0.0, read_only=True, units="V", precision=1)
    FAULT = pvproperty(read_only=True, **TEXT)
    JOB_ID = pvproperty(name="JOB:ID", read_only=True, **STRING)
    JOB_KIND = pvproperty(name="JOB:KIND", read_only=True, **STRING)
    JOB_STATE = pvproperty(name="JOB:STATE", read_only=True, value="idle", dtype=ChannelType.STRING)
    JOB_PROGRESS = pvproperty(name="JOB:PROGRESS", value=0.0, read_only=True, precision=2)
    CMD_ERROR = pvproperty(name="CMD:ERROR", read_only=True, **TEXT)

    LOOP_START = pvproperty(name="LOOP:START", value=0, doc="write 1: loop.start")
    LOOP_STOP = pvproperty(name="LOOP:STOP", value=0, doc="write 1: loop.stop")
    LOOP_GAIN = pvproperty(name="LOOP:GAIN", value=0.5, precision=3, doc="write: loop.gain")
    MIRROR_SAFE = pvproperty(name="MIRROR:SAFE", value=0, doc="write 1: mirror.safe")
    INTERACTION_MEASURE = pvproperty(name="INTERACTION:MEASURE", value=0, doc="write 1: interaction.measure")
    CALIBRATE = pvproperty(value=0, doc="write N > 0: calibrate with N iterations")
    JOB_CANCEL = pvproperty(name="JOB:CANCEL", value=0, doc="write 1: cancel the running job")

    def __init__(self, *args, daemon: DaemonSettings, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.daemon = daemon
        self._commands = DaemonClient(daemon, timeout_s=5.0)
        self._lock = threading.Lock()  # one command at a time on the command socket
        self._last_job: str | None = None

    # --- commands ------------------------------------------------------------------------
    async def _send(self, cmd: str, **arguments) -> dict:
        """Send one command from the executor; its refusal goes to CMD:ERROR and fails the put."""

        def call() -> dict:
            with self._lock:
                return self._commands.request(cmd, **arguments)

        try:
            result = await asyncio.get_running_loop().run_in_executor(None, call)
        except (DaemonError, DaemonUnavailable) as e:
            await self.CMD_ERROR.write(f"{cmd}: {e}"[:255])
            raise ValueError(f"{cmd}: {e}") from None
        await self.CMD_ERROR.write("")
        if isinstance(result, dict) and "job" in result and "state" in result:
            self._last_job = result["job"]
        return result

    @LOOP_START.putter
    async def LOOP_START(self, instance, value):
        if value:
            await self._send("loop.start")
        return 0

    @LOOP_STOP.putter
    async def LOOP_STOP(self, instance, value):
        if value:
            await self._send("loop.stop")
        return 0

    @LOOP_GAIN.putter
    async def LOOP_GAIN(self, instance, value):
        result = await self._send("loop.gain", gain=float(value))
        return result["gain"]

    @MIRROR_SAFE.putter
    async def MIRROR_SAFE(self, instance, value):
        if value:
            await self._send("mirror.safe")
        return 0

    @INTERACTION_MEASURE.putter
    async def INTERACTION_MEASURE(self, instance, value):
        if value:
            await self._send("interaction.measure")
        return 0

    @CALIBRATE.putter
    async def CALIBRATE(self, instance, value):
        if value > 0:
            await self._send("calibrate", iterations=int(value))
        return 0

    @JOB_CANCEL.putter
    async def JOB_CANCEL(self, instance, value):
        if value and self._last_job is not None:
            await self._send("job.cancel", job=self._last_job)
        return 0

    # --- status and telemetry ------------------------------------------------------------
    @CONNECTED.startup
    async def CONNECTED(self, instance, async_lib):
        """Poll status on a thread of its own; follow the event and heartbeat topics on another."""
        updates = async_lib.ThreadsafeQueue()
        threading.Thread(target=self._poll, args=(updates,), name="aoctl-epics-status", daemon=True).start()
        threading.Thread(target=self._listen, args=(updates,), name="aoctl-epics-events", daemon=True).start()
        while True:
            kind, doc = await updates.async_get()
            try:
                if kind == "status":
                    await self._show_status(doc)
                elif kind == "job":
                    await self._show_job(doc)
                elif kind == "down":
                    await self._show_down(doc)
                elif kind == "event":
                    await self.EVENT.write(f"{doc.get('kind', '')}: {doc.get('message', '')}"[:255])
                elif kind == "heartbeat":
                    await self.HEARTBEAT.write(int(doc.get("seq", 0)))
            except Exception:  # noqa: BLE001 - one bad update must not stop the IOC
                log.exception("could not show a %s update", kind)

    def _poll(self, updates) -> None:
        client = None
        while True:
            try:
                if client is None:
                    client = DaemonClient(self.daemon, timeout_s=2.0)
                status = client.request("status")
                updates.put(("status", status))
                job = self._last_job or (status.get("job") or {}).get("job")
                if job is not None:
                    updates.put(("job", client.request("job.status", job=job)))
            except (DaemonUnavailable, DaemonError, OSError) as e:
                updates.put(("down", str(e)))
                if client is not None:
                    client.close()
                client = None
            time.sleep(STATUS_PERIOD_S)

    def _listen(self, updates) -> None:
        while True:
            try:
                for topic, message in subscribe(self.daemon, ["event", "heartbeat"], timeout_s=None):
                    updates.put((topic, message))
            except Exception as e:  # noqa: BLE001 - resubscribe after any socket trouble
                log.warning("telemetry subscription lost (%s); subscribing again", e)
                time.sleep(1.0)

    async def _show_status(self, s: dict[str, Any]) -> None:
        ok = {"status": AlarmStatus.NO_ALARM, "severity": AlarmSeverity.NO_ALARM}
        loop, mirror = s["loop"], s["mirror"]
        await self.CONNECTED.write(1)

        async def number(pv, value) -> None:  # null (not measured yet): INVALID, UDF
            if value is None:
                await pv.write(pv.value, status=AlarmStatus.UDF, severity=AlarmSeverity.INVALID_ALARM)
            else:
                await pv.write(value, **ok)

        await self.LOOP_RUNNING.write(int(loop["running"]), **ok)
        await self.LOOP_STEPS.write(int(loop["steps"]), **ok)
        await number(self.LOOP_RMS_PX, loop["residual_rms_px"])
        await number(self.LOOP_RMS_WAVES, loop["residual_rms_waves"])
        await number(self.LOOP_RATE_HZ, loop["rate_hz"])
        await self.LOOP_SATURATIONS.write(int(loop["saturations"]), **ok)
        await self.LOOP_GAIN_RBV.write(float(loop["gain"]), **ok)
        strehl = s.get("strehl")
        await number(self.STREHL, None if strehl is None else strehl["estimate"])
        await number(self.STREHL_AGE_S, None if strehl is None else strehl["age_s"])
        unknown = mirror["state"] != "known"
        major = {"status": AlarmStatus.STATE, "severity": AlarmSeverity.MAJOR_ALARM}
        await self.MIRROR_STATE.write(mirror["state"], **(major if unknown else ok))
        await number(self.MIRROR_MAX_V, mirror["max_abs_v"])
        fault = s.get("fault") or ""
        await self.FAULT.write(fault[:255], **(major if fault else ok))
        job = s.get("job")
        if job is not None:
            await self._show_job({**job, "state": "running"})

    async def _show_job(self, info: dict[str, Any]) -> None:
        await self.JOB_ID.write(info["job"])
        await self.JOB_KIND.write(info["kind"])
        await self.JOB_STATE.write(info["state"])
        await self.JOB_PROGRESS.write(float(info["progress"]))

    async def _show_down(self, why: str) -> None:
        """The daemon does not answer: CONNECTED 0, every status PV INVALID with a COMM alarm."""
        await self.CONNECTED.write(0, status=AlarmStatus.COMM, severity=AlarmSeverity.INVALID_ALARM)
        for pv in (self.LOOP_RUNNING, self.LOOP_STEPS, self.LOOP_RMS_PX, self.LOOP_RMS_WAVES, self.LOOP_RATE_HZ,
                   self.LOOP_SATURATIONS, self.LOOP_GAIN_RBV, self.STREHL, self.STREHL_AGE_S, self.MIRROR_STATE,
                   self.MIRROR_MAX_V, self.FAULT):  # fmt: skip
            await pv.write(pv.value, status=AlarmStatus.COMM, severity=AlarmSeverity.INVALID_ALARM)


def serve_ioc(daemon: DaemonSettings, prefix: str, interfaces: list[str] | None = None) -> int:
    """Run the IOC until interrupted; 0 on Ctrl-C."""
    from caproto.server import run

    ioc = DaemonIOC(prefix=prefix, daemon=daemon)
    log.info("EPICS IOC for %s: %d PVs under %s", daemon.command_endpoint, len(ioc.pvdb), prefix)
    try:
        run(ioc.pvdb, interfaces=interfaces, log_pv_names=False)
    except KeyboardInterrupt:
        return 0
    return 0
