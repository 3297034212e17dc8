"""The interlock around every mirror driver, whichever driver it is.

Nothing reaches a driver except through `SafeMirror.apply`, which refuses non-finite
values, voltages outside the absolute limits and neighbouring segments further apart
than the plate tolerates (bimorph piezo plates crack under large local gradients), and
ramps any large change in steps no larger than the slew limit.  The mirror ramps to its
safe state on close, after a driver error, at interpreter exit and on SIGTERM.  It knows
what the outputs hold only from the controller's confirmation (drivers/mirror_state.py);
the limits are drivers/safety_limits.py, the records of its writes drivers/mirror_record.py.

One module of about 320 lines on purpose: the whole path from a command to the electrodes (checks,
ramps, the state through unconfirmed writes, the safe state on every ending) reads in one sitting.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from aoctl.core.errors import InputError

from . import exit_hooks
from .errors import DeviceError, OutOfRange
from .heartbeat import Lease
from .mirror import MirrorDriver
from .mirror_record import CommandLog, History
from .mirror_state import Known, MirrorState, Unknown
from .projection import project
from .safety_limits import SafetyLimits

__all__ = ["SafeMirror", "StateUnknown"]

log = logging.getLogger("aoctl.mirror")
CLOSE_READ_TRIES = 3  # read-backs at close before the state is given up as unknown
WriteListener = Callable[[float, np.ndarray, str], None]  # (unix time s, volts, reason) per confirmed write


class StateUnknown(DeviceError):
    """The controller may hold another vector than the host last confirmed, and no read-back said which."""


class SafeMirror:
    """A mirror driver behind the safety limits; the only path to the electrodes.

    It tracks what the controller may hold: before every write the state is marked unknown,
    and only the controller's confirmation makes it known again.  From an unknown state
    nothing moves until a read-back tells where the mirror is; every ramp starts there.
    """

    def __init__(
        self,
        driver: MirrorDriver,
        limits: SafetyLimits,
        name: str = "mirror",
        command_log: str | Path | None = None,
        history: int = 1000,
    ) -> None:
        lo, hi = driver.voltage_range
        if limits.min_v < lo or limits.max_v > hi:
            raise InputError(
                f"{name}: safety limits [{limits.min_v:g}, {limits.max_v:g}] V exceed the driver's range "
                f"[{lo:g}, {hi:g}] V"
            )
        self.driver, self.limits, self.name = driver, limits, name
        self.resolution_v = float(driver.resolution_v)
        # callers that saturate aim inside the limits by a DAC step, so the rounded vector is allowed
        self.command_limits = limits.narrowed(self.resolution_v)
        self.neighbours = np.array(driver.layout.neighbours, dtype=int).reshape(-1, 2)
        self.history = History(history)
        self.listeners: list[WriteListener] = [self.history] + ([CommandLog(command_log)] if command_log else [])
        self.state: MirrorState = Unknown("not open")
        self._lock = threading.RLock()
        self.writes = 0
        self.settled_at = 0.0  # time.monotonic() when the last write's surface has settled (driver.settle_s)
        self.last_error: DeviceError | None = None
        self.lease = driver.lease = Lease(limits.lease_s)  # what a controller's heartbeat asks before it beats
        driver.install_limits(limits.firmware(self.neighbours))

    @property
    def n_electrodes(self) -> int:
        return self.driver.n_electrodes

    @property
    def safe_state(self) -> np.ndarray:
        return np.full(self.n_electrodes, self.limits.safe_v)

    @property
    def simulated(self) -> bool:
        return bool(self.driver.simulated)

    # --- lifecycle ---------------------------------------------------------------------
    def open(self, start: np.ndarray | None = None) -> SafeMirror:
        """Open the driver, read what the controller holds and ramp from there to `start` (default safe_v)."""
        with self._lock:
            target = self.check(self.safe_state if start is None else start)
            self.driver.open()
            exit_hooks.install()
            exit_hooks.register(self)
            try:
                self._read_state("open")
                problem = self.limits.violations(self.state.volts, self.neighbours)
                if problem:
                    log.warning(
                        "%s: controller holds an unsafe state at open (%s); ramping to safe", self.name, problem
                    )
                with exit_hooks.shielded():
                    self._walk(target, "open")
            except BaseException:
                self._close_driver()
                raise
            return self

    def close(self) -> None:
        """Ramp to the safe state, then close the driver (even if the ramp fails)."""
        with self._lock:
            if not self.driver.is_open:
                return
            try:
                with exit_hooks.shielded():
                    for attempt in range(CLOSE_READ_TRIES):  # the last chance: ask again while nothing is known
                        try:
                            self.go_safe()
                            break
                        except StateUnknown:
                            if attempt == CLOSE_READ_TRIES - 1:
                                raise
                            time.sleep(0.1)
            except DeviceError as e:  # a dead link cannot be ramped; closing must still succeed
                self.last_error = e
                log.error("%s: could not ramp to the safe state on close: %s", self.name, e)
            finally:
                self._close_driver()

    def _close_driver(self) -> None:
        exit_hooks.unregister(self)
        try:
            self.driver.close()
        finally:
            if isinstance(self.state, Known):
                self.state = Unknown("closed")

    def __enter__(self) -> SafeMirror:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # --- commands ----------------------------------------------------------------------
    def check(self, volts: np.ndarray) -> np.ndarray:
        """The vector the outputs would hold (after the DAC's rounding) if it may be applied; OutOfRange
        (one line) if not."""
        v = np.asarray(volts, dtype=float)
        if v.shape != (self.n_electrodes,):
            raise OutOfRange(f"{self.name}: expected {self.n_electrodes} voltages, got shape {v.shape}")
        problem = self.limits.violations(v, self.neighbours)
        if problem is None:
            v = np.asarray(self.driver.quantize(v), float)
            problem = self.limits.violations(v, self.neighbours)
            if problem:
                problem += " after rounding to DAC codes"
        if problem:
            raise OutOfRange(f"{self.name}: refused: {problem}")
        return v

    def apply(self, volts: np.ndarray, reason: str = "") -> np.ndarray:
        """Apply an allowed vector, ramping in steps of at most max_step_v; returns what is applied."""
        target = self.check(volts)
        with self._lock:
            if not self.driver.is_open:
                raise DeviceError(f"{self.name}: not open")
            if isinstance(self.state, Unknown):
                self._read_state(reason or "command")
            try:
                self._walk(target, reason)
            except DeviceError as e:
                self.last_error = e
                if isinstance(self.state, Unknown):
                    self.state = Unknown(f"{self.state} ({type(e).__name__}: {e})")
                with exit_hooks.shielded():
                    self._recover()
                raise
            return self.state.volts.copy()

    def alive(self) -> None:
        """The control path vouches that it runs (a loop pass, a calibration step): renews the lease."""
        self.lease.renew()

    def hold(self, for_s: float):
        """`with mirror.hold(s):` a computation of at most s seconds that cannot renew the lease on its way."""
        return self.lease.hold(for_s)

    def go_safe(self) -> None:
        """Ramp every electrode to safe_v."""
        self.apply(self.safe_state, "safe state")

    def applied(self) -> np.ndarray:
        """The last vector the controller confirmed (V); StateUnknown if it is not known."""
        with self._lock:
            state = self.state
            if isinstance(state, Unknown):
                raise StateUnknown(f"{self.name}: state unknown ({state})")
            return state.volts.copy()

    @property
    def last_applied(self) -> np.ndarray | None:
        """The last confirmed vector (V), None while unknown; does not wait for a ramp in progress."""
        state = self.state
        return state.volts.copy() if isinstance(state, Known) else None

    @property
    def unknown(self) -> str | None:
        """Why the state is unknown (one line), None while it is known."""
        state = self.state
        return None if isinstance(state, Known) else str(state)

    def status(self) -> dict[str, Any]:
        state = self.state
        known = isinstance(state, Known)
        return {
            "name": self.name,
            "driver": self.driver.status(),
            "writes": self.writes,
            "state": "known" if known else "unknown",
            "unknown": None if known else str(state),
            "max_abs_v": float(np.max(np.abs(state.volts))) if known else None,
            "limits": self.limits.model_dump(),
            "simulated": self.simulated,
        }

    # --- internals ---------------------------------------------------------------------
    def _read_state(self, why: str) -> None:
        """Learn what the controller holds; StateUnknown (nothing moves) if it cannot be read."""
        try:
            held = np.asarray(self.driver.read_back(), float)
        except DeviceError as e:
            reason = self.state.reason if isinstance(self.state, Unknown) else why
            self.state = Unknown(reason, read_failure=str(e))
            log.error("%s: state unknown, refusing to move: %s", self.name, self.state)
            raise StateUnknown(
                f"{self.name}: the controller's state is unknown ({self.state}); refusing to move"
            ) from None
        if held.shape != (self.n_electrodes,) or not np.all(np.isfinite(held)):
            self.state = Unknown(f"read-back gave {held.shape} non-finite or misshapen voltages")
            raise StateUnknown(f"{self.name}: {self.state}; refusing to move")
        self.state = Known(held)

    def _write(self, volts: np.ndarray, reason: str) -> None:
        """One write, checked against the limits and the known state, the state unknown until confirmed."""
        v = np.asarray(volts, float)
        if isinstance(self.state, Unknown):
            raise StateUnknown(f"{self.name}: state unknown ({self.state}); refusing to move")
        now = self.state.volts
        step = float(np.max(np.abs(v - now)))
        if not step <= self.limits.max_step_v + 1e-9:
            raise OutOfRange(f"{self.name}: refused: a step of {step:.2f} V, more than max_step_v")
        excess = self.limits.excess(v, self.neighbours)
        if excess > 1e-9:  # only on the way out of a state that already breaks a limit: no worse by a DAC step
            was = self.limits.excess(now, self.neighbours)
            if not (was > 1e-9 and excess <= was + self.resolution_v + 1e-9):
                raise OutOfRange(f"{self.name}: refused: {self.limits.violations(v, self.neighbours)}")
        self.state = Unknown(f"write '{reason or 'command'}' not confirmed")
        self.driver.write(v)  # whatever this raises (a device error, a signal), the state stays unknown
        self.state = Known(v.copy())
        self.lease.renew()
        self.writes += 1
        self.settled_at = time.monotonic() + float(self.driver.settle_s)
        t = time.time()
        log.debug("%s: applied %s (max |V| %.1f)", self.name, reason or "command", float(np.max(np.abs(v))))
        for listener in self.listeners:
            listener(t, v, reason)

    def _walk(self, target: np.ndarray, reason: str) -> None:
        """Write the ramp from the current vector to `target`, step_interval_s apart."""
        steps = self._ramp(self.state.volts, target)
        n = len(steps)
        for k, step in enumerate(steps, 1):
            self._write(step, reason if n == 1 else f"{reason} (ramp {k}/{n})")
            if k < n and self.limits.step_interval_s:
                time.sleep(self.limits.step_interval_s)

    def _ramp(self, start: np.ndarray, target: np.ndarray) -> list[np.ndarray]:
        """Vectors the outputs can hold, from start (exclusive) to target (inclusive), no electrode moving
        more than max_step_v.  A straight line between allowed vectors stays allowed (the limits are
        convex); each point is rounded to the DAC inside the limits narrowed by one DAC step."""
        if np.array_equal(start, target):
            return []
        lsb = self.resolution_v
        room = max(self.limits.max_step_v - 4 * lsb, self.limits.max_step_v / 2)
        n = max(1, math.ceil(float(np.max(np.abs(target - start))) / room - 1e-9))
        from_allowed = self.limits.excess(start, self.neighbours) <= 1e-9
        out = []
        for k in range(1, n):
            p = start + (target - start) * (k / n)
            if lsb:
                q = np.asarray(self.driver.quantize(p), float)
                if from_allowed and self.limits.excess(q, self.neighbours) > 1e-9:
                    q = np.asarray(self.driver.quantize(project(self.command_limits, p, self.neighbours)), float)
                p = q
            out.append(p)
        return out + [target]

    def _recover(self) -> None:
        """After a driver error: learn what the controller holds, then try to ramp it to safe."""
        if isinstance(self.state, Known):  # the error came before a write: still read what is held
            self.state = Unknown("after a fault")
        try:
            self._read_state("after a fault")
        except DeviceError as e:
            log.error("%s: cannot ramp to the safe state after a fault: %s", self.name, e)
            return
        try:
            self._walk(self.check(self.safe_state), "recovery to safe")
        except DeviceError as e:
            log.error("%s: could not ramp to the safe state after a fault: %s", self.name, e)
            if isinstance(self.state, Unknown):  # a refused recovery step: the controller may have moved on its own
                try:
                    self._read_state("after a failed recovery")
                except DeviceError:
                    pass
