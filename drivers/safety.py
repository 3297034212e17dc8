"""The safety layer around every mirror driver, whichever driver it is.

Nothing reaches a driver except through `SafeMirror.apply`, which refuses non-finite
values, voltages outside the absolute limits and neighbouring segments further apart
than the plate tolerates (bimorph piezo plates crack under large local gradients), and
ramps any large change in steps no larger than the slew limit.  The mirror ramps to its
safe state on close, after a driver error, at interpreter exit and on SIGTERM.  Every
vector written to the driver is logged with its time.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from aoctl.errors import InputError

from . import exit_hooks
from .errors import DeviceError, OutOfRange
from .heartbeat import Lease
from .mirror import FirmwareLimits, MirrorDriver

log = logging.getLogger("aoctl.mirror")
CLOSE_READ_TRIES = 3  # read-backs at close before the state is given up as unknown


class SafetyLimits(BaseModel):
    """Limits of config.toml [mirror.safety]; no caller can exceed them."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_v: float = Field(-300.0, description="lowest voltage of any electrode, V")
    max_v: float = Field(300.0, description="highest voltage of any electrode, V")
    max_neighbour_delta_v: float = Field(200.0, gt=0, description="largest difference between adjacent segments")
    max_step_v: float = Field(50.0, gt=0, description="largest change of any electrode in one write; larger ramps")
    step_interval_s: float = Field(0.005, ge=0, description="pause between ramp steps")
    safe_v: float = Field(0.0, description="the voltage of every electrode in the safe state")
    lease_s: float = Field(
        10.0,
        gt=0,
        le=3600,
        description="a controller's heartbeat keeps it armed this long after the control path last spoke "
        "(a write, a loop pass, a calibration step); then its watchdog ramps the mirror to safe",
    )

    @model_validator(mode="after")
    def _check(self) -> SafetyLimits:
        if not self.min_v < self.max_v:
            raise ValueError("min_v must be below max_v")
        if not self.min_v <= self.safe_v <= self.max_v:
            raise ValueError("safe_v must lie within [min_v, max_v]")
        return self

    def violations(self, volts: np.ndarray, neighbours: np.ndarray) -> str | None:
        """Why `volts` may not be applied (one line), or None."""
        v = np.asarray(volts, float)
        bad = ~np.isfinite(v)
        if bad.any():
            return f"electrode {int(np.flatnonzero(bad)[0])} is {v[bad][0]} (NaN/inf refused)"
        lo, hi = v < self.min_v - 1e-9, v > self.max_v + 1e-9
        if lo.any() or hi.any():
            i = int(np.flatnonzero(lo | hi)[0])
            return f"electrode {i} at {v[i]:.1f} V is outside [{self.min_v:g}, {self.max_v:g}] V"
        if len(neighbours):
            d = np.abs(v[neighbours[:, 0]] - v[neighbours[:, 1]])
            k = int(np.argmax(d))
            if d[k] > self.max_neighbour_delta_v + 1e-9:
                i, j = neighbours[k]
                return (
                    f"electrodes {i} and {j} differ by {d[k]:.1f} V, more than the "
                    f"{self.max_neighbour_delta_v:g} V neighbours may"
                )
        return None

    def excess(self, volts: np.ndarray, neighbours: np.ndarray) -> float:
        """How far (V) `volts` is beyond the absolute and neighbour limits at worst; 0 if allowed."""
        v = np.asarray(volts, float)
        if not np.all(np.isfinite(v)):
            return math.inf
        worst = max(float(np.max(v - self.max_v)), float(np.max(self.min_v - v)), 0.0)
        if len(neighbours):
            d = np.abs(v[neighbours[:, 0]] - v[neighbours[:, 1]])
            worst = max(worst, float(np.max(d)) - self.max_neighbour_delta_v)
        return worst

    def narrowed(self, margin_v: float) -> SafetyLimits:
        """These limits pulled in by margin_v (a DAC step): vectors within them stay within these after
        rounding to codes.  For callers that saturate (the loop's projection and constrained fit)."""
        if margin_v <= 0:
            return self
        return self.model_copy(
            update={
                "min_v": self.min_v + margin_v,
                "max_v": self.max_v - margin_v,
                "max_neighbour_delta_v": max(self.max_neighbour_delta_v - 2 * margin_v, margin_v),
            }
        )

    def project(self, volts: np.ndarray, neighbours: np.ndarray, iterations: int = 200) -> np.ndarray:
        """The nearest-looking allowed vector: clip, then pull violating neighbours together.

        For callers (the loop) that saturate rather than fail; `apply` still checks the result.
        """
        v = np.clip(np.nan_to_num(np.asarray(volts, float), nan=self.safe_v), self.min_v, self.max_v)
        if not len(neighbours):
            return v
        i, j = neighbours[:, 0], neighbours[:, 1]
        n = len(v)
        limit = self.max_neighbour_delta_v * (1 - 1e-6)
        for _ in range(iterations):
            d = v[i] - v[j]
            excess = np.sign(d) * np.maximum(np.abs(d) - limit, 0.0)
            hit = excess != 0
            if not hit.any():
                break
            corr = np.bincount(j, excess / 2, n) - np.bincount(i, excess / 2, n)
            counts = np.bincount(i, hit, n) + np.bincount(j, hit, n)
            v = np.clip(v + corr / np.maximum(counts, 1), self.min_v, self.max_v)
        return v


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
        self.history: deque[tuple[float, np.ndarray]] = deque(maxlen=history)
        self.command_log = Path(command_log) if command_log else None
        self._current: np.ndarray | None = None
        self.unknown: str | None = "not open"
        self._lock = threading.RLock()
        self.writes = 0
        self.settled_at = 0.0  # time.monotonic() when the last write's surface has settled (driver.settle_s)
        self.last_error: DeviceError | None = None
        self.lease = driver.lease = Lease(limits.lease_s)  # what a controller's heartbeat asks before it beats
        driver.install_limits(
            FirmwareLimits(
                limits.min_v,
                limits.max_v,
                limits.max_neighbour_delta_v,
                limits.max_step_v,
                limits.safe_v,
                limits.step_interval_s,
                tuple(map(tuple, self.neighbours.tolist())),
            )
        )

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
                problem = self.limits.violations(self._current, self.neighbours)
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
            if self.unknown is None:
                self.unknown = "closed"
                self._current = None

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
            if self._current is None:
                self._read_state(reason or "command")
            try:
                self._walk(target, reason)
            except DeviceError as e:
                self.last_error = e
                if self._current is None:
                    self.unknown = f"{self.unknown} ({type(e).__name__}: {e})"
                with exit_hooks.shielded():
                    self._recover()
                raise
            return self._current.copy()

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
            if self._current is None:
                raise StateUnknown(f"{self.name}: state unknown ({self.unknown})")
            return self._current.copy()

    @property
    def last_applied(self) -> np.ndarray | None:
        """The last confirmed vector (V), None while unknown; does not wait for a ramp in progress."""
        cur = self._current
        return None if cur is None else cur.copy()

    def status(self) -> dict[str, Any]:
        cur = self._current
        return {
            "name": self.name,
            "driver": self.driver.status(),
            "writes": self.writes,
            "state": "known" if cur is not None else "unknown",
            "unknown": self.unknown,
            "max_abs_v": None if cur is None else float(np.max(np.abs(cur))),
            "limits": self.limits.model_dump(),
            "simulated": self.simulated,
        }

    # --- internals ---------------------------------------------------------------------
    def _read_state(self, why: str) -> None:
        """Learn what the controller holds; StateUnknown (nothing moves) if it cannot be read."""
        try:
            held = np.asarray(self.driver.read_back(), float)
        except DeviceError as e:
            self.unknown = f"{(self.unknown or why).split('; read-back failed')[0]}; read-back failed: {e}"
            log.error("%s: state unknown, refusing to move: %s", self.name, self.unknown)
            raise StateUnknown(
                f"{self.name}: the controller's state is unknown ({self.unknown}); refusing to move"
            ) from None
        if held.shape != (self.n_electrodes,) or not np.all(np.isfinite(held)):
            self.unknown = f"read-back gave {held.shape} non-finite or misshapen voltages"
            raise StateUnknown(f"{self.name}: {self.unknown}; refusing to move")
        self._current, self.unknown = held, None

    def _write(self, volts: np.ndarray, reason: str) -> None:
        """One write, checked against the limits and the known state, the state unknown until confirmed."""
        v = np.asarray(volts, float)
        if self._current is None:
            raise StateUnknown(f"{self.name}: state unknown ({self.unknown}); refusing to move")
        now = self._current
        step = float(np.max(np.abs(v - now)))
        if not step <= self.limits.max_step_v + 1e-9:
            raise OutOfRange(f"{self.name}: refused: a step of {step:.2f} V, more than max_step_v")
        excess = self.limits.excess(v, self.neighbours)
        if excess > 1e-9:  # only on the way out of a state that already breaks a limit: no worse by a DAC step
            was = self.limits.excess(now, self.neighbours)
            if not (was > 1e-9 and excess <= was + self.resolution_v + 1e-9):
                raise OutOfRange(f"{self.name}: refused: {self.limits.violations(v, self.neighbours)}")
        self._current, self.unknown = None, f"write '{reason or 'command'}' not confirmed"
        self.driver.write(v)  # whatever this raises (a device error, a signal), the state stays unknown
        self._current, self.unknown = v.copy(), None
        self.lease.renew()
        self.writes += 1
        self.settled_at = time.monotonic() + float(self.driver.settle_s)
        t = time.time()
        self.history.append((t, v.copy()))
        log.debug("%s: applied %s (max |V| %.1f)", self.name, reason or "command", float(np.max(np.abs(v))))
        if self.command_log is not None:
            with self.command_log.open("a") as f:
                f.write(json.dumps({"t": t, "reason": reason, "volts": [round(float(x), 4) for x in v]}) + "\n")

    def _walk(self, target: np.ndarray, reason: str) -> None:
        """Write the ramp from the current vector to `target`, step_interval_s apart."""
        steps = self._ramp(self._current, target)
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
                    q = np.asarray(self.driver.quantize(self.command_limits.project(p, self.neighbours)), float)
                p = q
            out.append(p)
        return out + [target]

    def _recover(self) -> None:
        """After a driver error: learn what the controller holds, then try to ramp it to safe."""
        if self._current is not None:  # the error came before a write: still read what is held
            self._current, self.unknown = None, "after a fault"
        try:
            self._read_state("after a fault")
        except DeviceError as e:
            log.error("%s: cannot ramp to the safe state after a fault: %s", self.name, e)
            return
        try:
            self._walk(self.check(self.safe_state), "recovery to safe")
        except DeviceError as e:
            log.error("%s: could not ramp to the safe state after a fault: %s", self.name, e)
            if self._current is None:  # a refused recovery step: the controller may have moved on its own
                try:
                    self._read_state("after a failed recovery")
                except DeviceError:
                    pass
