"""The safety layer around every mirror driver, whichever driver it is.

Nothing reaches a driver except through `SafeMirror.apply`, which refuses non-finite
values, voltages outside the absolute limits and neighbouring segments further apart
than the plate tolerates (bimorph piezo plates crack under large local gradients), and
ramps any large change in steps no larger than the slew limit.  The mirror ramps to its
safe state on close, after a driver error, at interpreter exit and on SIGTERM.  Every
vector written to the driver is logged with its time.
"""

from __future__ import annotations

import atexit
import json
import logging
import math
import signal
import threading
import time
import weakref
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from aoctl.errors import InputError

from .errors import DeviceError, OutOfRange
from .mirror import MirrorDriver

log = logging.getLogger("aoctl.mirror")


class SafetyLimits(BaseModel):
    """Limits of config.toml [mirror.safety]; no caller can exceed them."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_v: float = -300.0
    max_v: float = 300.0
    max_neighbour_delta_v: float = Field(200.0, gt=0, description="largest difference between adjacent segments")
    max_step_v: float = Field(50.0, gt=0, description="largest change of any electrode in one write; larger ramps")
    step_interval_s: float = Field(0.005, ge=0, description="pause between ramp steps")
    safe_v: float = Field(0.0, description="the voltage of every electrode in the safe state")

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

    def lstsq(
        self,
        a: np.ndarray,
        target: np.ndarray,
        neighbours: np.ndarray,
        start: np.ndarray | None = None,
        iterations: int = 2000,
        tolerance: float = 1e-4,
    ) -> np.ndarray:
        """Volts v within these limits that minimise |a v - target|^2 (a quadratic programme).

        `a` maps volts to anything linear (a wavefront map, Noll coefficients, slopes).  An
        unconstrained fit of a bimorph to high-order shapes asks for neighbour differences far
        beyond the limits for a small gain; this is the best the mirror can really do.  The result
        is always allowed.
        """
        fit = ConstrainedFit(a, self, neighbours)
        return fit.solve(target, start, iterations=iterations, tolerance=tolerance)


class ConstrainedFit:
    """min |a v - target|^2 over the volts v the limits allow, for one `a` and many targets.

    ADMM on z = (volts, differences of neighbours) with z clipped to its bounds: exact
    projections and one linear system, factored once.  `solve` keeps its dual state, so a
    sequence of nearby targets (a saturated loop, step after step) starts where the last ended.
    """

    def __init__(self, a: np.ndarray, limits: SafetyLimits, neighbours: np.ndarray) -> None:
        a = np.asarray(a, float)
        self.limits = limits
        self.pairs = np.asarray(neighbours, int).reshape(-1, 2)
        n = a.shape[1]
        self.g = np.vstack([np.eye(n), np.eye(n)[self.pairs[:, 0]] - np.eye(n)[self.pairs[:, 1]]])  # z = g v
        limit = limits.max_neighbour_delta_v * (1 - 1e-6)
        self.lo = np.concatenate([np.full(n, limits.min_v), np.full(len(self.pairs), -limit)])
        self.hi = np.concatenate([np.full(n, limits.max_v), np.full(len(self.pairs), limit)])
        h = a.T @ a
        gg = self.g.T @ self.g
        self.rho = max(float(np.trace(h)) / float(np.trace(gg)), 1e-12)  # balances the fit and the constraints
        solve = np.linalg.inv(h + self.rho * gg)
        self._from_target = solve @ a.T  # v = _from_target @ target + _from_z @ (z - u)
        self._from_z = self.rho * solve @ self.g.T
        self._dual: np.ndarray | None = None

    def solve(
        self,
        target: np.ndarray,
        start: np.ndarray | None = None,
        iterations: int = 2000,
        tolerance: float = 1e-4,
    ) -> np.ndarray:
        """The allowed volts nearest the fit (residuals below `tolerance` volts), projected at the end."""
        base = self._from_target @ np.asarray(target, float)
        g, lo, hi, from_z = self.g, self.lo, self.hi, self._from_z
        v = np.zeros(g.shape[1]) if start is None else np.nan_to_num(np.asarray(start, float))
        z = np.clip(g @ v, lo, hi)
        u = np.zeros_like(z) if self._dual is None else self._dual
        for k in range(iterations):
            v = base + from_z @ (z - u)
            gv = g @ v
            z_old = z
            z = np.clip(gv + u, lo, hi)
            u = u + gv - z
            if k % 4 == 3 and np.max(np.abs(gv - z)) < tolerance and np.max(np.abs(z - z_old)) < tolerance:
                break
        self._dual = u
        return self.limits.project(v, self.pairs)


_live: weakref.WeakSet[SafeMirror] = weakref.WeakSet()
_hooks_lock = threading.Lock()
_hooks_installed = False


def _make_all_safe() -> None:
    for mirror in list(_live):
        try:
            mirror.close()
        except Exception as e:  # noqa: BLE001 - at exit, report and go on with the others
            log.error("could not bring %s to its safe state at exit: %s", mirror.name, e)


def _on_sigterm(signum, frame) -> None:
    # unwind normally: context managers close their mirrors, then atexit covers the rest
    raise SystemExit(128 + signum)


def _install_hooks() -> None:
    global _hooks_installed
    with _hooks_lock:
        if _hooks_installed:
            return
        atexit.register(_make_all_safe)
        if threading.current_thread() is threading.main_thread():
            if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None):
                signal.signal(signal.SIGTERM, _on_sigterm)
        _hooks_installed = True


class SafeMirror:
    """A mirror driver behind the safety limits; the only path to the electrodes."""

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
        self.neighbours = np.array(driver.layout.neighbours, dtype=int).reshape(-1, 2)
        self.history: deque[tuple[float, np.ndarray]] = deque(maxlen=history)
        self.command_log = Path(command_log) if command_log else None
        self._current: np.ndarray | None = None
        self._lock = threading.RLock()
        self.writes = 0
        self.last_error: DeviceError | None = None

    @property
    def n_electrodes(self) -> int:
        return self.driver.n_electrodes

    @property
    def safe_state(self) -> np.ndarray:
        return np.full(self.n_electrodes, self.limits.safe_v)

    # --- lifecycle ---------------------------------------------------------------------
    def open(self) -> SafeMirror:
        with self._lock:
            self.driver.open()
            _install_hooks()
            _live.add(self)
            self._current = np.asarray(self.driver.read_back(), float)
            problem = self.limits.violations(self._current, self.neighbours)
            if problem:
                log.warning("%s: controller holds an unsafe state at open (%s); ramping to safe", self.name, problem)
                self._write(self.limits.project(self._current, self.neighbours), "open: made safe")
            return self

    def close(self) -> None:
        """Ramp to the safe state, then close the driver (even if the ramp fails)."""
        with self._lock:
            if not self.driver.is_open:
                return
            try:
                self.go_safe()
            except DeviceError as e:  # a dead link cannot be ramped; closing must still succeed
                self.last_error = e
                log.error("%s: could not ramp to the safe state on close: %s", self.name, e)
            finally:
                _live.discard(self)
                self.driver.close()

    def __enter__(self) -> SafeMirror:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # --- commands ----------------------------------------------------------------------
    def check(self, volts: np.ndarray) -> np.ndarray:
        """The vector as float64 if it may be applied; OutOfRange (one line) if not."""
        v = np.asarray(volts, dtype=float)
        if v.shape != (self.n_electrodes,):
            raise OutOfRange(f"{self.name}: expected {self.n_electrodes} voltages, got shape {v.shape}")
        problem = self.limits.violations(v, self.neighbours)
        if problem:
            raise OutOfRange(f"{self.name}: refused: {problem}")
        return v

    def apply(self, volts: np.ndarray, reason: str = "") -> np.ndarray:
        """Apply an allowed vector, ramping in steps of at most max_step_v; returns what is applied."""
        target = self.check(volts)
        with self._lock:
            if self._current is None:
                raise DeviceError(f"{self.name}: not open")
            try:
                self._walk(target, reason)
            except DeviceError:
                self._recover()
                raise
            return self._current.copy()

    def go_safe(self) -> None:
        """Ramp every electrode to safe_v."""
        self.apply(self.safe_state, "safe state")

    def applied(self) -> np.ndarray:
        """The last vector the controller confirmed (V)."""
        with self._lock:
            if self._current is None:
                raise DeviceError(f"{self.name}: not open")
            return self._current.copy()

    @property
    def last_applied(self) -> np.ndarray | None:
        """The last confirmed vector (V) without waiting for a ramp in progress (for status reports)."""
        cur = self._current
        return None if cur is None else cur.copy()

    def status(self) -> dict[str, Any]:
        cur = None if self._current is None else self._current
        return {
            "name": self.name,
            "driver": self.driver.status(),
            "writes": self.writes,
            "max_abs_v": None if cur is None else float(np.max(np.abs(cur))),
            "limits": self.limits.model_dump(),
        }

    # --- internals ---------------------------------------------------------------------
    def _write(self, volts: np.ndarray, reason: str) -> None:
        self.check(volts)  # defence in depth: every single write is checked
        self.driver.write(volts)
        self._current = np.array(volts, float)
        self.writes += 1
        t = time.time()
        self.history.append((t, self._current.copy()))
        log.debug("%s: applied %s (max |V| %.1f)", self.name, reason or "command", float(np.max(np.abs(volts))))
        if self.command_log is not None:
            with self.command_log.open("a") as f:
                f.write(json.dumps({"t": t, "reason": reason, "volts": [round(float(x), 4) for x in volts]}) + "\n")

    def _walk(self, target: np.ndarray, reason: str) -> None:
        """Write the ramp from the current vector to `target`, step_interval_s apart."""
        steps = self._ramp(self._current, target)
        n = len(steps)
        for k, step in enumerate(steps, 1):
            self._write(step, reason if n == 1 else f"{reason} (ramp {k}/{n})")
            if k < n and self.limits.step_interval_s:
                time.sleep(self.limits.step_interval_s)

    def _ramp(self, start: np.ndarray, target: np.ndarray) -> list[np.ndarray]:
        """Vectors from start (exclusive) to target (inclusive), no electrode moving more than max_step_v.

        A straight line between allowed vectors stays allowed (the limits are convex).
        """
        n = max(1, math.ceil(float(np.max(np.abs(target - start))) / self.limits.max_step_v - 1e-9))
        return [target if k == n else start + (target - start) * (k / n) for k in range(1, n + 1)]

    def _recover(self) -> None:
        """After a driver error: learn what the controller holds, then try to ramp it to safe."""
        try:
            held = np.asarray(self.driver.read_back(), float)
            if held.shape == (self.n_electrodes,) and np.all(np.isfinite(held)):
                self._current = held
            self._walk(self.safe_state, "recovery to safe")
        except DeviceError as e:
            log.error("%s: could not ramp to the safe state after a fault: %s", self.name, e)
