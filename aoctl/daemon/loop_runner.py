"""The closed loop on its own thread, and the hardware lock every device command and job takes.

Whoever touches the hardware holds `hardware`.  The loop thread steps the loop while it is
switched on and no job holds the devices; it publishes the loop's telemetry at a fixed rate
(while a job steps the loop, the job's steps, with `driven_by` naming it) and, when asked, WFS
frames.  A driver error stops the loop: the safety layer has already
ramped the mirror to its safe state, the channels are re-synchronised, an event goes out.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from aoctl.control.loop import ClosedLoop
from aoctl.devices import Devices
from aoctl.process import adopt_in_thread
from drivers.errors import DeviceError, DeviceTimeout, OutOfRange

from . import messages as msg
from .messages import ProtocolError
from .telemetry import Telemetry

log = logging.getLogger("aoctl.daemon")

CAMERA_TIMEOUTS_TO_STOP = 5  # consecutive WFS frame timeouts that stop the loop
IDLE_POLL_S = 0.05  # how often a stopped or held loop thread looks again


def next_slot(slot: float, now: float, period: float) -> float:
    """The publish time after `slot`, served at `now`: a fixed rate (the next slot follows this one,
    not the time it was served); after a stall of more than a period, one period from now."""
    return slot + period if now - slot < period else now + period


def bin_frame(pixels: np.ndarray, binning: int) -> np.ndarray:
    """Sum `binning` x `binning` blocks (rows and columns beyond a whole block are dropped), uint32."""
    h, w = (pixels.shape[0] // binning) * binning, (pixels.shape[1] // binning) * binning
    p = pixels[:h, :w].astype(np.uint32)
    return p.reshape(h // binning, binning, w // binning, binning).sum(axis=(1, 3), dtype=np.uint32)


class LoopRunner:
    """Runs `loop` on a thread of its own while switched on; `held()` says a job has the devices."""

    def __init__(
        self,
        loop: ClosedLoop,
        devices: Devices,
        telemetry: Telemetry,
        rate_hz: float,
        held: Callable[[], bool],
        held_by: Callable[[], str | None] = lambda: None,
    ) -> None:
        """`held`: a job has the devices; `held_by`: its kind (what drives the loop meanwhile)."""
        self.loop, self.devices, self.telemetry = loop, devices, telemetry
        self.hardware = threading.RLock()
        self.fault: str | None = None
        self._lost_frames: dict[str, tuple[int, int]] = {}  # camera role -> (dropped, incomplete) last reported
        self.heartbeat = time.monotonic()  # the loop thread's; the watchdog checks it
        self.frames = (0, 4)  # WFS frames on telemetry: every N loop steps (0: off), binning
        self._period = 1.0 / rate_hz
        self._held, self._held_by = held, held_by
        self._on = threading.Event()
        self._stop = threading.Event()
        # the loop ran when a job took the devices, or a shot froze the mirror: it runs again after (a shot
        # is refused during a job and a job during a shot, so one flag serves both)
        self._resume = False
        self.shot: dict | None = None  # while the mirror is frozen for a shot: {"id", "until" (Unix s)}
        self._thaw_at = 0.0  # monotonic time the shot's window ends
        self._shot_lock = threading.Lock()
        self.on_thaw: Callable[[dict, str], None] = lambda shot, why: None
        self._saturated = False
        self._parked = False
        self._thread = threading.Thread(target=self._run, name="aoctl-loop", daemon=True)

    # --- the thread --------------------------------------------------------------------
    def start_thread(self) -> None:
        self._thread.start()

    def close(self) -> None:
        """Switch off and end the thread (waits up to 5 s)."""
        self._on.clear()
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)

    @property
    def closing(self) -> bool:
        return self._stop.is_set()

    def alive(self, stale_s: float = 5.0) -> bool:
        """The loop thread is running and not stuck."""
        return self._thread.is_alive() and time.monotonic() - self.heartbeat < stale_s

    def _run(self) -> None:
        adopt_in_thread()
        next_publish = 0.0
        published_steps = -1
        timeouts = 0
        while not self._stop.is_set():
            self.heartbeat = time.monotonic()
            if not self._held():  # a job that holds the devices vouches for the mirror itself
                self.devices.mirror.alive()
            if self.shot is not None:  # frozen: the mirror keeps its voltages, vouched for above
                if time.monotonic() >= self._thaw_at:
                    self.thaw("its window ended")
                else:
                    self._stop.wait(IDLE_POLL_S)
                continue
            if not self._on.is_set() and not self._held():
                self._on.wait(IDLE_POLL_S)
                continue
            if self._held():
                self._stop.wait(IDLE_POLL_S)
                now = time.monotonic()
                if now >= next_publish and self.loop.stats.steps != published_steps:  # the job steps the loop
                    next_publish = next_slot(next_publish, now, self._period)
                    published_steps = self.loop.stats.steps
                    self.telemetry.publish("loop", self.stats())
                continue
            if not self.hardware.acquire(timeout=0.1):
                continue
            try:
                if not self._on.is_set():
                    continue
                saturations = self.loop.stats.saturations
                self.loop.step()
                timeouts = 0
                self._note_saturation(self.loop.stats.saturations > saturations)
            except DeviceTimeout as e:
                timeouts += 1
                self.telemetry.event("fault", f"WFS frame timed out ({timeouts} in a row): {e}", "warning")
                if timeouts >= CAMERA_TIMEOUTS_TO_STOP:
                    self.on_fault(e)
            except DeviceError as e:
                self.on_fault(e)
            except Exception as e:  # noqa: BLE001 - the loop stops, the daemon lives
                log.exception("loop step failed")
                self.on_fault(e)
            finally:
                self.hardware.release()
            self._publish_frame()
            now = time.monotonic()
            if now >= next_publish:
                next_publish = next_slot(next_publish, now, self._period)
                self.telemetry.publish("loop", self.stats())
                self._note_lost_frames()

    def _publish_frame(self) -> None:
        every, binning = self.frames
        last = self.loop.last_frame
        if every and last is not None and self.loop.stats.steps % every == 0:
            self.telemetry.publish_frame(
                {"camera": "wfs", "frame_number": last.frame_number, "binning": binning,
                 "exposure_s": last.exposure_s},
                bin_frame(last.pixels, binning),
            )  # fmt: skip

    def _note_saturation(self, saturated: bool) -> None:
        """An event when the loop starts hitting the safety limits and when it stops (not every step), and a
        fault event once when it has sat there with no gain (ClosedLoop.parked)."""
        parked = self.loop.parked()
        if parked and not self._parked:
            self.telemetry.event(
                "fault",
                f"mirror held at its safety limits for {self.loop.stats.saturated_run} steps with no gain in slope "
                "error: the reference asks for more than the mirror makes (set a smaller one, or measure the "
                "interaction matrix again)",
                "warning",
            )
        self._parked = parked
        if saturated != self._saturated:
            self._saturated = saturated
            if saturated:
                self.telemetry.event("limits", "loop commands projected into the safety limits", "warning")
            else:
                self.telemetry.event("limits", "loop commands within the safety limits again")

    # --- switching -----------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._on.is_set()

    def switch_on(self) -> None:
        self.fault = None
        self.loop.restart_clock()
        self._on.set()
        self.telemetry.event("loop", "started", running=True)

    def switch_off(self) -> bool:
        """Stop the loop (and keep a running job from restarting it); True if it was running.

        Without a job, waits until the loop thread is out of its step; with one, the loop is not
        stepping anyway and waiting would block the command thread for the job's length.
        """
        was = self._on.is_set() or self._resume
        self._on.clear()
        self._resume = False
        if not self._held() and self.hardware.acquire(timeout=2.0):
            self.hardware.release()
        if was:
            self.telemetry.event("loop", "stopped", running=False)
        return was

    def freeze(self, shot_id: str, window_s: float) -> dict:
        """Hold the mirror at its present voltages for `window_s`: the loop pauses (to resume after) and no
        job starts; the loop thread ends it when the window is over."""
        with self._shot_lock:
            self.suspend()
            if not self._held() and self.hardware.acquire(timeout=2.0):  # out of the step under way
                self.hardware.release()
            self._thaw_at = time.monotonic() + window_s
            self.shot = {"id": shot_id, "until": time.time() + window_s}
            return dict(self.shot)

    def thaw(self, why: str) -> dict | None:
        """End the freeze (its window over, released, or the mirror sent to safe); the loop runs again if it
        ran before and nothing stopped it since.  The shot that ended, or None."""
        with self._shot_lock:
            shot, self.shot = self.shot, None
            if shot is None:
                return None
            self.resume()
        self.on_thaw(shot, why)
        return shot

    def suspend(self) -> None:
        """A job takes the devices (holding `hardware`), or a shot freezes the mirror: the loop pauses, to
        resume after."""
        self._resume = self._on.is_set()
        self._on.clear()

    def resume(self) -> None:
        """The job or the freeze has ended: the loop runs again if it ran before and nothing stopped it since."""
        if self._resume and self.loop.control is not None and not self._stop.is_set():
            self._on.set()
        self._resume = False

    def on_fault(self, error: Exception) -> None:
        """Stop the loop (no resume after a job); the channels follow what the safety layer left."""
        self._on.clear()
        self._resume = False
        self.fault = f"{type(error).__name__}: {error}"
        try:
            self.devices.channels.resync()
        except DeviceError as e:
            log.error("could not read the mirror after the fault: %s", e)
        self.telemetry.event("fault", f"loop stopped: {self.fault}", "error")
        self.telemetry.event("loop", "stopped", "warning", running=False)
        mirror = self.devices.mirror
        if mirror.last_applied is None:
            self.telemetry.event("mirror", f"state unknown: {mirror.unknown}; the mirror will not move", "error")

    # --- the devices for a command -------------------------------------------------------
    def with_devices(self, fn: Callable[[], Any], wait_s: float = 2.0) -> Any:
        """Run fn holding the hardware; busy if it stays held; driver errors as error replies."""
        if not self.hardware.acquire(timeout=wait_s):
            raise ProtocolError(msg.BUSY, "the devices are busy")
        try:
            return fn()
        except OutOfRange as e:
            raise ProtocolError(msg.OUT_OF_RANGE, str(e)) from None
        except DeviceError as e:
            self.on_fault(e)
            raise ProtocolError(msg.DEVICE_ERROR, str(e)) from None
        finally:
            self.hardware.release()

    def go_safe(self) -> None:
        """Ramp the mirror to its safe state (the caller holds the hardware)."""
        self.devices.mirror.go_safe()
        self.devices.channels.resync()
        self.telemetry.event("mirror", "ramped to the safe state")

    def _note_lost_frames(self) -> None:
        """A warning event when a camera's driver counted frames dropped (gaps in its frame ids) or incomplete
        since the last one: at most once per telemetry period, with the counts so far."""
        for role, camera in (("wfs", self.devices.wfs_camera), ("focal", self.devices.focal_camera)):
            s = camera.status()
            counts = (s.get("dropped") or 0, s.get("incomplete") or 0)
            before = self._lost_frames.get(role, (0, 0))
            if counts[0] > before[0] or counts[1] > before[1]:
                self.telemetry.event(
                    "fault",
                    f"{role} camera: {counts[0] - before[0]} frames dropped, {counts[1] - before[1]} incomplete "
                    f"(since it was opened: {counts[0]} and {counts[1]})",
                    "warning",
                    camera=role,
                    dropped=counts[0],
                    incomplete=counts[1],
                )
            self._lost_frames[role] = counts

    def stats(self) -> dict[str, Any]:
        s = self.loop.stats
        driven_by = self._held_by()
        return {
            "running": self._on.is_set() or driven_by is not None,
            "driven_by": driven_by,
            "steps": s.steps,
            "residual_rms_px": s.residual_rms_px,
            "residual_rms_waves": s.residual_rms_waves,
            "rate_hz": s.rate_hz,
            "latency_ms": s.latency_s * 1e3,
            "saturations": s.saturations,
            "valid_subapertures": s.valid_subapertures,
            "gain": self.loop.config.gain,
            "leak": self.loop.config.leak,
        }
