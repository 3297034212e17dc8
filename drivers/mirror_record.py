"""Listeners of the interlock's confirmed writes: a command log (JSON lines) and a recent history."""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path

import numpy as np


class CommandLog:
    """Appends {"t": unix s, "reason": ..., "volts": [...]} per confirmed write to a JSON-lines file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def __call__(self, t: float, volts: np.ndarray, reason: str) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps({"t": t, "reason": reason, "volts": [round(float(x), 4) for x in volts]}) + "\n")


class History(deque):
    """The last `maxlen` confirmed writes as (unix s, volts)."""

    def __init__(self, maxlen: int) -> None:
        super().__init__(maxlen=maxlen)

    def __call__(self, t: float, volts: np.ndarray, reason: str) -> None:
        self.append((t, volts.copy()))
