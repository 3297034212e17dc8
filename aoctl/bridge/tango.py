"""A Tango device server in front of the daemon (`aoctl bridge tango`), with pytango.

One device (default `aoctl/ao/1`) of class `AdaptiveOptics`, a client of `aoctl serve` in a
process of its own (aoctl/bridge/follower.py: status polled twice a second, events heard, the
daemon's restarts survived). Its State is the first that applies of

    FAULT    a device fault, or the daemon does not answer
    ALARM    the mirror's state is unknown
    RUNNING  the loop closed or a job running
    STANDBY  the mirror at its safe voltage
    ON       idle

and its Status says why. Attributes carry units, formats and limits; a value not measured
yet reads with quality INVALID. Change events are pushed when a value or its quality changes
(and for State and Status); the main attributes are also polled by Tango for periodic events.

Tango has no authentication of its own: the commands and writes that move the mirror are
refused unless the bridge runs with writes allowed (`--allow-writes`, or `[daemon.tango]
allow_writes`), beside whatever the facility's Tango access control (TangoAccessControl)
allows. MirrorSafe is always allowed, as in the daemon. Control ownership is the daemon's: the
bridge is one client, refused `not_controller` while another client holds control.

Optional: pip install 'aoctl[tango]'.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import tango
from tango import AttrQuality, AttrWriteType, DevState
from tango.server import Device, attribute, command, device_property

from aoctl.daemon.client import DaemonError, DaemonUnavailable
from aoctl.daemon.settings import DaemonSettings, load_client_config

from .follower import STATUS_PERIOD_S, DaemonCommands, DaemonFollower, unanswered

log = logging.getLogger("aoctl.bridge")

MAX_ELECTRODES = 1024  # MirrorVoltages' longest spectrum
FOCAL_MAX_PX = 512  # FocalImage's largest side
PERIODIC_MS = 1000  # Tango polls the main attributes this often: their periodic events
VALID, INVALID, ALARM = AttrQuality.ATTR_VALID, AttrQuality.ATTR_INVALID, AttrQuality.ATTR_ALARM


class Launch:
    """What `aoctl bridge tango` hands the device before the server starts (a database, when used, may
    override it with the device properties ConfigFile and AllowWrites)."""

    daemon: DaemonSettings | None = None
    allow_writes: bool = False


def _value(doc: dict | None, *path: str) -> Any:
    for key in path:
        if doc is None:
            return None
        doc = doc.get(key)
    return doc


class AdaptiveOptics(Device):
    """The adaptive-optics daemon (aoctl serve) as a Tango device."""

    ConfigFile = device_property(dtype=str, default_value="", doc="aoctl config.toml whose [daemon] to follow")
    AllowWrites = device_property(dtype=bool, default_value=False, doc="accept what moves the mirror")

    # --- attributes ------------------------------------------------------------------
    LoopRunning = attribute(dtype=bool, polling_period=PERIODIC_MS, doc="the loop is closed")
    LoopGain = attribute(
        dtype=float, access=AttrWriteType.READ_WRITE, min_value=0.0, max_value=1.0, format="%.3f",
        doc="the integrator gain (0, 1]; writing it is loop.gain",
    )  # fmt: skip
    LoopResidualWaves = attribute(
        dtype=float, unit="waves", format="%.4f", polling_period=PERIODIC_MS, max_warning=0.1, max_alarm=0.25,
        doc="RMS of the slope error as a wavefront, waves",
    )  # fmt: skip
    LoopResidualPx = attribute(dtype=float, unit="px", format="%.4f", doc="RMS slope error, pixels")
    LoopRateHz = attribute(dtype=float, unit="Hz", format="%.1f", doc="loop steps per second")
    LoopSteps = attribute(dtype=int, doc="steps since the loop was started")
    StrehlEstimate = attribute(
        dtype=float, format="%.3f", min_value=0.0, polling_period=PERIODIC_MS,
        doc="the latest calibration's estimated Strehl ratio of the reference it left on the loop (INVALID before any)",
    )  # fmt: skip
    StrehlUncertainty = attribute(
        dtype=float, format="%.4f", min_value=0.0,
        doc="one standard deviation of StrehlEstimate (INVALID before any calibration, or where it is unknown)",
    )  # fmt: skip
    StrehlAgeS = attribute(dtype=float, unit="s", format="%.0f", doc="how long ago that calibration ran")
    ReferenceRmsWaves = attribute(dtype=float, unit="waves", format="%.4f", doc="RMS of the WFS reference")
    MirrorVoltages = attribute(
        dtype=(float,), max_dim_x=MAX_ELECTRODES, unit="V", format="%.1f", doc="each electrode's applied voltage"
    )
    MirrorMaxVoltage = attribute(
        dtype=float, unit="V", format="%.1f", polling_period=PERIODIC_MS, doc="the largest |voltage| applied"
    )
    JobId = attribute(dtype=str, doc="the job in view: the running one, else the last this bridge started")
    JobKind = attribute(dtype=str)
    JobState = attribute(dtype=str, doc="running, done, failed or cancelled")
    JobProgress = attribute(dtype=float, min_value=0.0, max_value=1.0, format="%.2f")
    LastError = attribute(dtype=str, doc="the last refusal or fault, one line (empty: none)")
    ShotActive = attribute(dtype=bool, doc="the mirror is frozen for a shot")
    ShotId = attribute(dtype=str, doc="the shot it is frozen for (empty: none)")
    FocalImage = attribute(
        dtype=((float,),), max_dim_x=FOCAL_MAX_PX, max_dim_y=FOCAL_MAX_PX,
        doc="the latest calibration's in-focus image, unit flux, background off (INVALID before any)",
    )  # fmt: skip

    EVENTS = ("LoopRunning", "LoopGain", "LoopResidualWaves", "LoopRateHz", "StrehlEstimate", "StrehlUncertainty",
              "MirrorMaxVoltage", "JobId", "JobState", "JobProgress", "LastError", "ShotActive", "State",
              "Status")  # fmt: skip

    def init_device(self) -> None:
        super().init_device()
        daemon = load_client_config(self.ConfigFile).daemon if self.ConfigFile else Launch.daemon
        self.daemon = daemon or load_client_config(None).daemon
        self.allow_writes = bool(self.AllowWrites or Launch.allow_writes)
        self._lock = threading.Lock()
        self._status: dict | None = None
        self._mirror: dict | None = None
        self._job: dict | None = None
        self._down: str | None = "the daemon has not answered yet"
        self._error = ""
        self._focal: tuple[str, np.ndarray] | None = None  # (run_dir, image)
        self._pushed: dict[str, tuple] = {}
        self._latest = self._readings()  # made once per update (_push_changes); every read returns from it
        self._closing = False
        for name in self.EVENTS:
            self.set_change_event(name, True, False)
        self.set_state(DevState.INIT)
        self.set_status(f"connecting to the daemon at {self.daemon.command_endpoint}")
        self.follower = DaemonFollower(
            self.daemon, self._on_update, STATUS_PERIOD_S, also=("mirror.get",), thread_context=tango.EnsureOmniThread
        )
        self.commands = DaemonCommands(self.daemon, self.follower)
        self.follower.start()
        log.info("AdaptiveOptics %s follows %s; writes %s", self.get_name(), self.daemon.command_endpoint,
                 "allowed" if self.allow_writes else "refused (MirrorSafe always allowed)")  # fmt: skip

    def delete_device(self) -> None:
        self._closing = True
        self.follower.stop()  # joins its threads: nothing pushes an event on a deleted device
        self.commands.close()

    # --- following the daemon (the follower's threads) ---------------------------------
    def _on_update(self, kind: str, doc: Any) -> None:
        if self._closing:
            return
        with self._lock:
            if kind == "status":
                self._status, self._down = doc, None
            elif kind == "mirror.get":
                self._mirror = doc
            elif kind == "job":
                self._job = doc
            elif kind == "down":
                self._down, self._status, self._mirror = doc, None, None
            elif kind == "restarted":
                self._job = None
            else:
                return
            state, why = self._state()
        self.set_state(state)
        self.set_status(why)
        self._push_changes()

    def _state(self) -> tuple[DevState, str]:
        """(State, Status) from what the daemon last said: the first that applies."""
        s = self._status
        if self._down is not None or s is None:
            return DevState.FAULT, f"the daemon does not answer: {self._down}"
        if s.get("fault"):
            return DevState.FAULT, f"device fault: {s['fault']}"
        mirror = s["mirror"]
        if mirror["state"] != "known":
            return DevState.ALARM, f"the mirror's state is unknown: {mirror.get('unknown') or ''}"
        job = s.get("job")
        if job is not None:
            return DevState.RUNNING, f"job {job['job']} ({job['kind']}) running, {100 * job['progress']:.0f} %"
        shot = s.get("shot")
        if shot is not None:
            return DevState.STANDBY, f"mirror frozen for shot {shot['id']}, {shot['remaining_s']:.1f} s more"
        if s["loop"]["running"]:
            return DevState.RUNNING, f"loop closed at {s['loop']['rate_hz'] or 0:.1f} Hz"
        applied = _value(self._mirror, "applied_v")
        if applied is not None and np.allclose(applied, mirror["safe_v"], atol=0.5):
            return DevState.STANDBY, f"the mirror at its safe voltage ({mirror['safe_v']:g} V), loop open"
        return DevState.ON, "idle: loop open, no job"

    def _readings(self) -> dict[str, tuple[Any, AttrQuality]]:
        """Every attribute's (value, quality) from the last status (INVALID where not measured)."""
        s, m, j = self._status, self._mirror, self._job

        def number(value, default=0.0, alarm: bool = False) -> tuple[Any, AttrQuality]:
            if value is None or (isinstance(value, float) and not math.isfinite(value)):
                return default, INVALID
            return value, ALARM if alarm else VALID

        loop = _value(s, "loop")
        strehl = _value(s, "strehl")
        applied = _value(m, "applied_v")
        out = {
            "LoopRunning": number(_value(loop, "running"), False),
            "LoopGain": number(_value(loop, "gain")),
            "LoopResidualWaves": number(_value(loop, "residual_rms_waves")),
            "LoopResidualPx": number(_value(loop, "residual_rms_px")),
            "LoopRateHz": number(_value(loop, "rate_hz")),
            "LoopSteps": number(_value(loop, "steps"), 0),
            "StrehlEstimate": number(_value(strehl, "estimate")),
            "StrehlUncertainty": number(_value(strehl, "uncertainty")),
            "StrehlAgeS": number(_value(strehl, "age_s")),
            "ReferenceRmsWaves": number(_value(s, "reference", "rms_waves")),
            "MirrorVoltages": number(None if applied is None else [float(v) for v in applied], []),
            "MirrorMaxVoltage": number(_value(s, "mirror", "max_abs_v")),
            "JobId": (_value(j, "job") or "", VALID),
            "JobKind": (_value(j, "kind") or "", VALID),
            "JobState": (_value(j, "state") or "idle", VALID),
            "JobProgress": number(_value(j, "progress"), 0.0) if j is not None else (0.0, VALID),
            "LastError": (self._error or (_value(s, "fault") or ""), VALID),
            "ShotActive": number(None if s is None else s.get("shot") is not None, False),
            "ShotId": (_value(s, "shot", "id") or "", VALID),
        }
        return out

    def _push_changes(self) -> None:
        """The readings made again from what the daemon last said, and a change event for each that changed."""
        with self._lock:
            readings = self._latest = self._readings()
        now = time.time()
        for name in self.EVENTS:
            if name in ("State", "Status"):
                value = self.get_state() if name == "State" else self.get_status()
                if self._pushed.get(name) != (value,):
                    self._pushed[name] = (value,)
                    self.push_change_event(name)
                continue
            value, quality = readings[name]
            key = (value if not isinstance(value, list) else tuple(value), quality)
            if self._pushed.get(name) == key:
                continue
            self._pushed[name] = key
            self.push_change_event(name, value, now, quality)

    def _read(self, name: str):
        value, quality = self._latest[name]
        return value, time.time(), quality

    # --- attribute reads -------------------------------------------------------------
    def read_LoopRunning(self):
        return self._read("LoopRunning")

    def read_LoopGain(self):
        return self._read("LoopGain")

    def write_LoopGain(self, value: float) -> None:
        if not math.isfinite(value) or not 0.0 < value <= 1.0:
            self._refuse("LoopGain", f"the gain must lie in (0, 1], got {value}")
        self._send("loop.gain", "LoopGain", moves=True, gain=float(value))

    def read_LoopResidualWaves(self):
        return self._read("LoopResidualWaves")

    def read_LoopResidualPx(self):
        return self._read("LoopResidualPx")

    def read_LoopRateHz(self):
        return self._read("LoopRateHz")

    def read_LoopSteps(self):
        return self._read("LoopSteps")

    def read_StrehlEstimate(self):
        return self._read("StrehlEstimate")

    def read_StrehlUncertainty(self):
        return self._read("StrehlUncertainty")

    def read_StrehlAgeS(self):
        return self._read("StrehlAgeS")

    def read_ReferenceRmsWaves(self):
        return self._read("ReferenceRmsWaves")

    def read_MirrorVoltages(self):
        return self._read("MirrorVoltages")

    def read_MirrorMaxVoltage(self):
        return self._read("MirrorMaxVoltage")

    def read_JobId(self):
        return self._read("JobId")

    def read_JobKind(self):
        return self._read("JobKind")

    def read_JobState(self):
        return self._read("JobState")

    def read_JobProgress(self):
        return self._read("JobProgress")

    def read_LastError(self):
        return self._read("LastError")

    def read_ShotActive(self):
        return self._read("ShotActive")

    def read_ShotId(self):
        return self._read("ShotId")

    def read_FocalImage(self):
        image = self._focal_image()
        if image is None:
            return np.zeros((1, 1)), time.time(), INVALID
        return image, time.time(), VALID

    def _focal_image(self) -> np.ndarray | None:
        """The newest calibration's in-focus image (its final measurement, else its last iteration's)."""
        from aoctl.control.report.record import focus_image

        try:
            runs = self.commands.send("calibration.history", limit=1)["runs"]
        except (DaemonError, DaemonUnavailable):
            return None
        if not runs:
            return None
        run_dir = Path(runs[0]["run_dir"])
        if self._focal is not None and self._focal[0] == str(run_dir):
            return self._focal[1]
        frames = sorted((run_dir / "frames").glob("*.npz"))
        final = run_dir / "frames" / "final.npz"
        path = final if final.exists() else (frames[-1] if frames else None)
        if path is None:
            return None
        try:
            image = focus_image(path)[:FOCAL_MAX_PX, :FOCAL_MAX_PX]
        except Exception as e:  # noqa: BLE001 - an unreadable file is an INVALID image, not a broken device
            log.warning("focal image %s not read: %s", path, e)
            return None
        self._focal = (str(run_dir), image)
        return image

    # --- commands --------------------------------------------------------------------
    def _refuse(self, origin: str, message: str, reason: str = "AOCTL_REFUSED") -> None:
        self._error = f"{origin}: {message}"[:255]
        self._push_changes()
        tango.Except.throw_exception(reason, message, f"AdaptiveOptics.{origin}")

    def _send(self, cmd: str, origin: str, moves: bool, **arguments) -> dict:
        if moves and not self.allow_writes:
            self._refuse(
                origin,
                "writes that move the mirror are off on this bridge: start it with --allow-writes "
                "([daemon.tango] allow_writes) where Tango access control guards the device",
                "AOCTL_WRITES_OFF",
            )
        try:
            result = self.commands.send(cmd, **arguments)
        except DaemonError as e:
            self._refuse(origin, str(e), f"AOCTL_{e.code.upper()}")
        except DaemonUnavailable as e:
            self._refuse(origin, str(e), "AOCTL_NO_DAEMON")
        self._error = ""
        self._push_changes()
        return result

    @command(doc_in="", doc_out="")
    def StartLoop(self) -> None:
        self._send("loop.start", "StartLoop", moves=True)

    @command
    def StopLoop(self) -> None:
        self._send("loop.stop", "StopLoop", moves=True)

    @command(dtype_out=str, doc_out="the job id")
    def MeasureInteraction(self) -> str:
        return self._send("interaction.measure", "MeasureInteraction", moves=True)["job"]

    @command(dtype_in=int, doc_in="iterations (1..100)", dtype_out=str, doc_out="the job id")
    def Calibrate(self, iterations: int) -> str:
        if not 1 <= iterations <= 100:
            self._refuse("Calibrate", f"iterations must lie in 1..100, got {iterations}")
        return self._send("calibrate", "Calibrate", moves=True, iterations=int(iterations))["job"]

    @command(dtype_out=str, doc_out="the job cancelled")
    def CancelJob(self) -> str:
        job = self.follower.job_in_view
        if job is None:
            self._refuse("CancelJob", "no job to cancel")
        self._send("job.cancel", "CancelJob", moves=True, job=job)
        return job

    @command(dtype_in=tango.DevVarDoubleStringArray, doc_in="([window_s], [shot_id])")
    def FreezeForShot(self, argument) -> None:
        """Hold the mirror at its voltages for a shot (shot.freeze): it moves nothing, so it is allowed like
        MirrorSafe; refused while a job runs."""
        (window,), (shot_id,) = argument if len(argument[0]) == 1 and len(argument[1]) == 1 else ((0.0,), ("",))
        if not shot_id or not math.isfinite(window) or not 0 < window <= 600:
            self._refuse("FreezeForShot", "give ([window_s in (0, 600]], [shot_id])")
        self._send("shot.freeze", "FreezeForShot", moves=False, shot_id=shot_id, window_s=float(window))

    @command
    def ReleaseShot(self) -> None:
        self._send("shot.release", "ReleaseShot", moves=True)

    @command
    def MirrorSafe(self) -> None:
        """Stop the loop and ramp the mirror to its safe voltage: always allowed, by any client."""
        self._send("mirror.safe", "MirrorSafe", moves=False)


def serve_tango(daemon: DaemonSettings, device: str, allow_writes: bool, nodb: bool, port: int | None) -> int:
    """Run the device server until interrupted (0); with a Tango database (TANGO_HOST) or without (nodb)."""
    Launch.daemon, Launch.allow_writes = daemon, allow_writes
    instance = device.replace("/", "_")
    args = ["aoctl-tango", instance]
    if nodb:
        args += ["-nodb", "-dlist", device]
        if port is not None:
            args += ["-port", str(port)]
        log.info("Tango device %s without a database: tango://%s:%s/%s#dbase=no", device, "HOST",
                 port if port is not None else "PORT", device)  # fmt: skip
    elif port is not None:
        args += ["-ORBendPoint", f"giop:tcp::{port}"]
    why = unanswered(daemon)
    if why is not None:
        log.warning("%s; the device is in FAULT and follows the daemon when it answers", why)
    AdaptiveOptics.run_server(args=args)
    return 0
