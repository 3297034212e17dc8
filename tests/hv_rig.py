"""Helpers for the HV controller tests: polling, a host process to send signals to, the emulator's DAC, and
the state an earlier host left on it."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from drivers.dac import ChannelCalibration
from drivers.mirror import ElectrodeLayout

ROOT = Path(__file__).parents[1]
N = ElectrodeLayout().n_electrodes
CAL = ChannelCalibration.uniform(N, -300.0, 300.0)  # the emulator's 16-bit DAC over the driver's default range


def left_armed(emu, volts: np.ndarray, safe_v: float = 0.0) -> None:
    """The state an earlier host left: armed at `volts` (V), the power-up tables (a step of the whole code
    range), the watchdog off, and the outputs log starting there."""
    with emu.lock:
        emu.codes = CAL.to_codes(volts)
        emu.safe = CAL.to_codes(np.full(N, safe_v))
        emu.armed, emu.watchdog_ms, emu.faults = True, 0, 0
        emu.outputs = [(0.0, emu.codes.copy())]


def wait_until(condition, timeout_s: float, poll_s: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(poll_s)
    return bool(condition())


def _default_signals() -> None:
    """SIGINT at its default in the host, also when the tests run in a shell's background (SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_host(port: str, settings: dict) -> subprocess.Popen:
    """`python -m sim.hv_host` on `port`; returns once it printed "ready" (the mirror is open)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim.hv_host", port, json.dumps(settings)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_default_signals,
    )  # fmt: skip
    line = proc.stdout.readline()
    if line.strip() != "ready":
        proc.kill()
        raise RuntimeError(f"host did not start: {line!r} {proc.stderr.read()[-2000:]}")
    return proc
