"""Helpers for the HV controller tests: polling, and a host process to send signals to."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).parents[1]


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
