"""An EPICS Channel Access IOC in front of the daemon (`aoctl bridge epics`), with caproto.

The IOC is a client of `aoctl serve` like any other (aoctl/bridge/follower.py): status is polled
into PVs twice a second (with alarm severities: a value not measured yet is INVALID/UDF, the
mirror's state unknown or a fault is a MAJOR alarm, a daemon that does not answer makes every
status PV INVALID with a COMM alarm), telemetry events update PVs as they come (EVENT,
HEARTBEAT), and writes to the command PVs send the daemon's commands (LOOP:START, LOOP:STOP,
LOOP:GAIN, MIRROR:SAFE, INTERACTION:MEASURE, CALIBRATE, JOB:CANCEL, SHOT:FREEZE with SHOT:ID,
SHOT:RELEASE).  A refused command answers the put with an error and leaves its reason in
CMD:ERROR.  A PV is posted to its monitors only when its value or alarm changes, so no PV
updates faster than its source: status PVs at most at the poll rate (and at once after a
daemon event), EVENT and HEARTBEAT once per message.  The IOC serves on loopback unless an
interface is named ([daemon.epics] interfaces, --interface or EPICS_CAS_INTF_ADDR_LIST).

Optional: pip install 'aoctl[epics]'.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import os
from typing import Any

from caproto import AlarmSeverity, AlarmStatus, ChannelType
from caproto.server import PVGroup, pvproperty

from aoctl.daemon.client import DaemonError, DaemonUnavailable
from aoctl.daemon.settings import DaemonSettings

from .follower import STATUS_PERIOD_S, DaemonCommands, DaemonFollower, unanswered

log = logging.getLogger("aoctl.bridge")

STRING = {"dtype": ChannelType.STRING, "value": ""}  # up to 39 characters
TEXT = {"dtype": ChannelType.CHAR, "max_length": 256, "report_as_string": True, "value": ""}  # longer text
OK = {"status": AlarmStatus.NO_ALARM, "severity": AlarmSeverity.NO_ALARM}
UNDEFINED = {"status": AlarmStatus.UDF, "severity": AlarmSeverity.INVALID_ALARM}
COMM = {"status": AlarmStatus.COMM, "severity": AlarmSeverity.INVALID_ALARM}
MAJOR = {"status": AlarmStatus.STATE, "severity": AlarmSeverity.MAJOR_ALARM}


def pv(name: str, **kwargs) -> pvproperty:
    """A PV with an alarm of its own (caproto's default shares one alarm across the group, so that every
    alarm change of one PV would be posted to the monitors of all)."""
    return pvproperty(name=name, alarm_group=name, **kwargs)


def command(name: str, doc: str) -> pvproperty:
    """A command PV taking whole numbers: a double, so that a fraction reaches the putter and is refused
    (an integer PV would truncate 2.5 to 2 before anyone saw it)."""
    return pv(name, value=0.0, precision=0, doc=doc)


def whole(name: str, value: float, lowest: int = 0) -> int:
    if value != int(value) or value < lowest:
        raise ValueError(f"{name} takes a whole number >= {lowest}, got {value:g}")
    return int(value)


class DaemonIOC(PVGroup):
    """The daemon's status as PVs, its commands as writable PVs."""

    CONNECTED = pv("CONNECTED", value=0, read_only=True, doc="1 while the daemon answers status")
    HEARTBEAT = pv("HEARTBEAT", value=0, read_only=True, doc="seq of the daemon's last heartbeat")
    EVENT = pv("EVENT", read_only=True, doc="the daemon's last event", **TEXT)

    LOOP_RUNNING = pv("LOOP:RUNNING", value=0, read_only=True)
    LOOP_STEPS = pv("LOOP:STEPS", value=0, read_only=True)
    LOOP_RMS_PX = pv("LOOP:RMS_PX", value=0.0, read_only=True, units="px", precision=4)
    LOOP_RMS_WAVES = pv("LOOP:RMS_WAVES", value=0.0, read_only=True, units="waves", precision=4)
    LOOP_RATE_HZ = pv("LOOP:RATE_HZ", value=0.0, read_only=True, units="Hz", precision=1)
    LOOP_SATURATIONS = pv("LOOP:SATURATIONS", value=0, read_only=True)
    LOOP_GAIN_RBV = pv("LOOP:GAIN_RBV", value=0.0, read_only=True, precision=3)
    STREHL = pv("STREHL", value=0.0, read_only=True, precision=3, doc="the reference left on the loop's")
    STREHL_UNC = pv("STREHL:UNC", value=0.0, read_only=True, precision=4,
                    doc="one standard deviation of STREHL (INVALID: unknown)")  # fmt: skip
    STREHL_AGE_S = pv("STREHL:AGE_S", value=0.0, read_only=True, units="s", precision=0)
    MIRROR_STATE = pv("MIRROR:STATE", read_only=True, **STRING)
    MIRROR_MAX_V = pv("MIRROR:MAX_V", value=0.0, read_only=True, units="V", precision=1)
    FAULT = pv("FAULT", read_only=True, **TEXT)
    JOB_ID = pv("JOB:ID", read_only=True, **STRING)
    JOB_KIND = pv("JOB:KIND", read_only=True, **STRING)
    JOB_STATE = pv("JOB:STATE", read_only=True, value="idle", dtype=ChannelType.STRING)
    JOB_PROGRESS = pv("JOB:PROGRESS", value=0.0, read_only=True, precision=2)
    CMD_ERROR = pv("CMD:ERROR", read_only=True, **TEXT)
    SHOT_ACTIVE = pv("SHOT:ACTIVE", value=0, read_only=True, doc="1 while the mirror is frozen for a shot")
    SHOT_REMAINING_S = pv("SHOT:REMAINING_S", value=0.0, read_only=True, units="s", precision=1)

    LOOP_START = command("LOOP:START", "write 1: loop.start")
    LOOP_STOP = command("LOOP:STOP", "write 1: loop.stop")
    LOOP_GAIN = pv("LOOP:GAIN", value=0.5, precision=3, doc="write: loop.gain")
    MIRROR_SAFE = command("MIRROR:SAFE", "write 1: mirror.safe")
    INTERACTION_MEASURE = command("INTERACTION:MEASURE", "write 1: interaction.measure")
    CALIBRATE = command("CALIBRATE", "write N > 0: calibrate with N iterations")
    JOB_CANCEL = command("JOB:CANCEL", "write 1: cancel the running job")
    SHOT_ID = pv("SHOT:ID", doc="the next shot's id (letters, digits, _ . : / -)", **STRING)
    SHOT_FREEZE = pv("SHOT:FREEZE", value=0.0, precision=1, units="s", doc="write W > 0: shot.freeze SHOT:ID for W s")
    SHOT_RELEASE = command("SHOT:RELEASE", "write 1: shot.release")

    def __init__(self, *args, daemon: DaemonSettings, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.daemon = daemon
        self._updates = None  # the queue the follower's threads fill; made at startup
        self.follower = DaemonFollower(daemon, self._queue, STATUS_PERIOD_S)
        self.commands = DaemonCommands(daemon, self.follower)

    def _status_pvs(self) -> tuple:
        return (self.LOOP_RUNNING, self.LOOP_STEPS, self.LOOP_RMS_PX, self.LOOP_RMS_WAVES, self.LOOP_RATE_HZ,
                self.LOOP_SATURATIONS, self.LOOP_GAIN_RBV, self.STREHL, self.STREHL_UNC, self.STREHL_AGE_S,
                self.MIRROR_STATE, self.MIRROR_MAX_V, self.FAULT, self.SHOT_ACTIVE, self.SHOT_REMAINING_S)  # fmt: skip

    def _queue(self, kind: str, doc: Any) -> None:
        if self._updates is not None:
            self._updates.put((kind, doc))

    # --- commands ------------------------------------------------------------------------
    async def _send(self, cmd: str, **arguments) -> dict:
        """Send one command from the executor; its refusal goes to CMD:ERROR and fails the put."""
        try:
            result = await asyncio.get_running_loop().run_in_executor(
                None, lambda: self.commands.send(cmd, **arguments)
            )
        except (DaemonError, DaemonUnavailable) as e:
            await self.CMD_ERROR.write(f"{cmd}: {e}"[:255])
            raise ValueError(f"{cmd}: {e}") from None
        await self.CMD_ERROR.write("")
        return result

    async def _whole(self, name: str, value: float) -> int:
        """`value` as a whole number; a fraction fails the put, with its reason in CMD:ERROR."""
        try:
            return whole(name, value)
        except ValueError as e:
            await self.CMD_ERROR.write(str(e)[:255])
            raise

    async def _trigger(self, name: str, value: float, cmd: str, **arguments) -> float:
        if await self._whole(name, value):
            await self._send(cmd, **arguments)
        return 0.0

    @LOOP_START.putter
    async def LOOP_START(self, instance, value):
        return await self._trigger("LOOP:START", value, "loop.start")

    @LOOP_STOP.putter
    async def LOOP_STOP(self, instance, value):
        return await self._trigger("LOOP:STOP", value, "loop.stop")

    @LOOP_GAIN.putter
    async def LOOP_GAIN(self, instance, value):
        result = await self._send("loop.gain", gain=float(value))
        return result["gain"]

    @MIRROR_SAFE.putter
    async def MIRROR_SAFE(self, instance, value):
        return await self._trigger("MIRROR:SAFE", value, "mirror.safe")

    @INTERACTION_MEASURE.putter
    async def INTERACTION_MEASURE(self, instance, value):
        return await self._trigger("INTERACTION:MEASURE", value, "interaction.measure")

    @CALIBRATE.putter
    async def CALIBRATE(self, instance, value):
        n = await self._whole("CALIBRATE", value)
        if n > 0:
            await self._send("calibrate", iterations=n)
        return 0.0

    @JOB_CANCEL.putter
    async def JOB_CANCEL(self, instance, value):
        n = await self._whole("JOB:CANCEL", value)
        job = self.follower.job_in_view
        if n and job is not None:
            await self._send("job.cancel", job=job)
        return 0.0

    @SHOT_FREEZE.putter
    async def SHOT_FREEZE(self, instance, value):
        if value > 0:
            await self._send("shot.freeze", shot_id=self.SHOT_ID.value or "unnamed", window_s=float(value))
        return 0.0

    @SHOT_RELEASE.putter
    async def SHOT_RELEASE(self, instance, value):
        return await self._trigger("SHOT:RELEASE", value, "shot.release")

    # --- status and telemetry ------------------------------------------------------------
    @CONNECTED.startup
    async def CONNECTED(self, instance, async_lib):
        """Every status PV undefined until the daemon answers; then follow it (aoctl/bridge/follower.py)."""
        await self.CONNECTED.write(0, **COMM)
        for p in self._status_pvs():
            await p.write(p.value, **UNDEFINED)
        self._updates = async_lib.ThreadsafeQueue()
        self.follower.start()
        while True:
            kind, doc = await self._updates.async_get()
            try:
                if kind == "status":
                    await self._show_status(doc)
                elif kind == "job":
                    await self._show_job(doc)
                elif kind == "down":
                    await self._show_down(doc)
                elif kind == "restarted":
                    await self._show_job({"job": "", "kind": "", "state": "idle", "progress": 0.0})
                elif kind == "event":
                    await self.EVENT.write(f"{doc.get('kind', '')}: {doc.get('message', '')}"[:255])
                elif kind == "heartbeat":
                    await self.HEARTBEAT.write(int(doc.get("seq", 0)))
            except Exception:  # noqa: BLE001 - one bad update must not stop the IOC
                log.exception("could not show a %s update", kind)

    @staticmethod
    async def _set(p, value, alarm: dict) -> None:
        """Post `value` with `alarm` only if either differs from what the PV holds (monitors see changes)."""
        same_alarm = p.alarm.status == alarm["status"] and p.alarm.severity == alarm["severity"]
        if same_alarm and p.value == value:
            return
        await p.write(value, **alarm)

    async def _number(self, p, value) -> None:
        """null (not measured yet): INVALID, UDF, the value left as it was."""
        await (self._set(p, p.value, UNDEFINED) if value is None else self._set(p, value, OK))

    async def _show_status(self, s: dict[str, Any]) -> None:
        loop, mirror = s["loop"], s["mirror"]
        await self._set(self.CONNECTED, 1, OK)
        await self._set(self.LOOP_RUNNING, int(loop["running"]), OK)
        await self._set(self.LOOP_STEPS, int(loop["steps"]), OK)
        await self._number(self.LOOP_RMS_PX, loop["residual_rms_px"])
        await self._number(self.LOOP_RMS_WAVES, loop["residual_rms_waves"])
        await self._number(self.LOOP_RATE_HZ, loop["rate_hz"])
        await self._set(self.LOOP_SATURATIONS, int(loop["saturations"]), OK)
        await self._set(self.LOOP_GAIN_RBV, float(loop["gain"]), OK)
        strehl = s.get("strehl")
        await self._number(self.STREHL, None if strehl is None else strehl["estimate"])
        await self._number(self.STREHL_UNC, None if strehl is None else strehl.get("uncertainty"))
        await self._number(self.STREHL_AGE_S, None if strehl is None else round(strehl["age_s"]))
        unknown = mirror["state"] != "known"
        await self._set(self.MIRROR_STATE, mirror["state"], MAJOR if unknown else OK)
        await self._number(self.MIRROR_MAX_V, mirror["max_abs_v"])
        fault = (s.get("fault") or "")[:255]
        await self._set(self.FAULT, fault, MAJOR if fault else OK)
        shot = s.get("shot")
        await self._set(self.SHOT_ACTIVE, int(shot is not None), OK)
        await self._set(self.SHOT_REMAINING_S, 0.0 if shot is None else round(shot["remaining_s"], 1), OK)
        job = s.get("job")
        if job is not None:
            await self._show_job({**job, "state": "running"})

    async def _show_job(self, info: dict[str, Any]) -> None:
        await self._set(self.JOB_ID, info["job"], OK)
        await self._set(self.JOB_KIND, info["kind"], OK)
        await self._set(self.JOB_STATE, info["state"], OK)
        await self._set(self.JOB_PROGRESS, round(float(info["progress"]), 2), OK)

    async def _show_down(self, why: str) -> None:
        """The daemon does not answer: CONNECTED 0, every status PV INVALID with a COMM alarm."""
        await self._set(self.CONNECTED, 0, COMM)
        for p in self._status_pvs():
            await self._set(p, p.value, COMM)


def choose_interfaces(flags: list[str] | None, setting: list[str]) -> list[str]:
    """--interface flags, else EPICS_CAS_INTF_ADDR_LIST, else [daemon.epics] interfaces (loopback by default)."""
    if flags:
        return flags
    env = os.environ.get("EPICS_CAS_INTF_ADDR_LIST", "").split()
    return env or list(setting)


def _loopback(address: str) -> bool:
    try:
        return ipaddress.ip_address(address).is_loopback
    except ValueError:
        return address == "localhost"


def serve_ioc(daemon: DaemonSettings, prefix: str | None = None, interfaces: list[str] | None = None) -> int:
    """Run the IOC until interrupted; 0 on Ctrl-C."""
    from caproto.server import run

    prefix = prefix or daemon.epics.prefix
    chosen = choose_interfaces(interfaces, daemon.epics.interfaces)
    ioc = DaemonIOC(prefix=prefix, daemon=daemon)
    log.info("EPICS IOC for %s: %d PVs under %s, on %s", daemon.command_endpoint, len(ioc.pvdb), prefix,
             ", ".join(chosen))  # fmt: skip
    beyond = [a for a in chosen if not _loopback(a)]
    if beyond:
        log.warning("serving on %s: every Channel Access client there can move the mirror", ", ".join(beyond))
    why = unanswered(daemon)
    if why is not None:
        log.warning("%s; the IOC serves with CONNECTED = 0 and follows the daemon when it answers", why)
    try:
        run(ioc.pvdb, interfaces=chosen, log_pv_names=False)
    except KeyboardInterrupt:
        return 0
    finally:
        ioc.follower.stop()
        ioc.commands.close()
    return 0
