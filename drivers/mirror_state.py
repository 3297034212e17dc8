"""What the interlock knows of the controller's outputs: a vector it confirmed, or nothing and why."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Known:
    """The controller confirmed (by an echo or a read-back) that its outputs hold `volts` (V)."""

    volts: np.ndarray


@dataclass(frozen=True)
class Unknown:
    """The outputs may hold another vector than the last confirmed one: `reason`, and the last failed
    read-back's error if one was tried."""

    reason: str
    read_failure: str | None = None

    def __str__(self) -> str:
        return self.reason if self.read_failure is None else f"{self.reason}; read-back failed: {self.read_failure}"


MirrorState = Known | Unknown
