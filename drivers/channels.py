"""The mirror command as a sum of named channels (flat, loop, calibration offsets, ...).

As cacao and catkit2 compose DM commands: each channel is set and read on its own, the
mirror gets their sum through the safety layer.  A channel update that the safety layer
refuses leaves every channel as it was.
"""

from __future__ import annotations

import threading

import numpy as np

from .errors import OutOfRange
from .safety import SafeMirror

DEFAULT_CHANNELS = ("flat", "loop", "calibration")


class MirrorChannels:
    """Named voltage channels (V) summed onto one SafeMirror."""

    def __init__(self, mirror: SafeMirror, names: tuple[str, ...] = DEFAULT_CHANNELS) -> None:
        if len(set(names)) != len(names) or not names:
            raise ValueError(f"channel names must be unique and non-empty, got {names}")
        self.mirror = mirror
        self._channels = {name: np.zeros(mirror.n_electrodes) for name in names}
        self._lock = threading.Lock()

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._channels)

    def get(self, name: str) -> np.ndarray:
        with self._lock:
            return self._vector(name).copy()

    def total(self) -> np.ndarray:
        with self._lock:
            return sum(self._channels.values())

    def set(self, name: str, volts: np.ndarray) -> np.ndarray:
        """Replace one channel and apply the new sum; returns the applied total."""
        return self.update({name: volts})

    def update(self, channels: dict[str, np.ndarray]) -> np.ndarray:
        """Replace several channels at once (one write); nothing changes if the sum is refused."""
        with self._lock:
            new = dict(self._channels)
            for name, volts in channels.items():
                self._vector(name)
                v = np.asarray(volts, float)
                if v.shape != (self.mirror.n_electrodes,):
                    raise OutOfRange(f"channel {name!r}: expected {self.mirror.n_electrodes} voltages, got {v.shape}")
                new[name] = v.copy()
            applied = self.mirror.apply(sum(new.values()), reason="channels " + ",".join(channels))
            self._channels = new
            return applied

    def resync(self) -> None:
        """After the safety layer moved the mirror on its own (fault recovery, safe state): every channel
        but the first cleared, the first ("flat") kept, "loop" (or the last channel) taking the difference,
        so the sum is again what the controller holds."""
        held = self.mirror.applied()
        with self._lock:
            first, *others = self._channels
            if not others:
                self._channels[first] = held
                return
            for name in others:
                self._channels[name] = np.zeros(self.mirror.n_electrodes)
            self._channels["loop" if "loop" in others else others[-1]] = held - self._channels[first]

    def clear(self, name: str) -> np.ndarray:
        return self.set(name, np.zeros(self.mirror.n_electrodes))

    def _vector(self, name: str) -> np.ndarray:
        try:
            return self._channels[name]
        except KeyError:
            raise OutOfRange(f"no mirror channel {name!r} (channels: {', '.join(self._channels)})") from None
