"""What an earlier host left on the HV controller, and bringing it down within this host's limits.

A controller left armed (an earlier host killed, or one that never disarmed) holds its outputs
where that host put them, under that host's limit tables, or under the power-up ones: a step
limit of the whole code range, the safe codes at mid-scale, the watchdog perhaps off.  ARM 0
then ramps to its safe codes with its own step limit, which can be the whole way in one step
(docs/hv_protocol.md, "Opening and closing", step 3).  So before anything that can move an
output the host reads what the controller holds (outputs, tables, watchdog), and where the
controller's own ramp would break this host's limits it brings the outputs to the
controller's safe codes itself, in SETs of at most this host's step, first.  Then ARM 0 has
nothing left to ramp.

What the host cannot do: stop a firmware ramp already running (protocol 2 has no command for
it: it waits and says so), or disarm a controller whose safe codes lie outside this host's
window without the firmware ramping there (it refuses, leaving the controller as it was).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from .errors import DeviceFault
from .hv_frames import TABLE_HIGH, TABLE_LOW, TABLE_SAFE, TABLE_SCALARS
from .hv_protocol import HVProtocol

log = logging.getLogger("aoctl.drivers.hv")


@dataclass(frozen=True)
class HeldState:
    """What the controller holds at open: its outputs and limit tables, in DAC codes."""

    codes: np.ndarray
    max_step: int
    safe: np.ndarray
    watchdog_ms: int

    @classmethod
    def read(cls, p: HVProtocol) -> HeldState:
        """READ and the LIMITS queries: nothing here can move an output."""
        n = p.n
        scalars = p.read_table(TABLE_SCALARS, 3)
        safe = p.read_table(TABLE_SAFE, n + 1)
        if len(scalars) != 3 or len(safe) != n + 1 or scalars[0] != TABLE_SCALARS or safe[0] != TABLE_SAFE:
            raise DeviceFault("HV controller: its LIMITS query replies are not the tables asked for")
        watchdog = p.query_watchdog()
        return cls(p.read_codes(), int(scalars[1]), safe[1:].astype(np.int64), int(watchdog[0]))

    def firmware_ramp_steps(self) -> int:
        """Steps the controller's own ramp from `codes` to `safe` takes (0: already there)."""
        d = int(np.max(np.abs(self.safe - self.codes)))
        return 0 if d == 0 else int(np.ceil(d / max(self.max_step, 1)))


def ramp_codes(start: np.ndarray, target: np.ndarray, max_step: int) -> list[np.ndarray]:
    """The straight line from `start` to `target` in steps of at most `max_step` codes, `target` last.

    On a straight line every neighbour difference is between its start and its end value, so a
    neighbour limit that both ends keep holds all the way, and one the start breaks is broken
    less at every step."""
    d = int(np.max(np.abs(target - start)))
    if d == 0:
        return []
    n = int(np.ceil(d / max(max_step, 1)))
    return [np.rint(start + (target - start) * (k / n)).astype(np.int64) for k in range(1, n + 1)]


def bring_down(
    p: HVProtocol, held: HeldState, tables: dict[int, np.ndarray], interval_s: float, watchdog_ms: int, ramp_ms: int
) -> int:
    """Make the controller's disarm ramp harmless to this host's `tables` (codes); the SETs it sent.

    Refuses (DeviceFault, nothing moved) where the controller's safe codes lie outside this host's
    window: its ramp would end outside it whatever the host does first."""
    low, high = tables[TABLE_LOW], tables[TABLE_HIGH]
    step = int(tables[TABLE_SCALARS][0])
    if np.any(held.safe < low) or np.any(held.safe > high):
        outside = np.flatnonzero((held.safe < low) | (held.safe > high))
        raise DeviceFault(
            f"HV controller was left armed with safe codes outside this host's limits (electrodes "
            f"{', '.join(map(str, outside[:8]))}): its own ramp at disarm would end there; left as found, "
            "armed: bring it down by hand or power-cycle it with the HV off"
        )
    # the controller's ramp is a straight line as this host's is (ramp_codes): only its step can be worse
    if held.max_step <= step or held.firmware_ramp_steps() == 0:
        # its own ramp keeps this host's limits: the watchdog first (the controller takes it while armed),
        # so a host killed from here on still ends at the safe codes, within the limits
        p.set_watchdog(watchdog_ms, ramp_ms)
        return 0
    log.warning(
        "HV controller left armed at up to %d codes from its safe codes, with a step limit of %d codes "
        "(this host's: %d): brought there in this host's steps before disarming",
        int(np.max(np.abs(held.safe - held.codes))), held.max_step, step,
    )  # fmt: skip
    # its ramp would jump: no watchdog may fire it until the outputs are at the safe codes.  A host killed
    # on the way leaves the controller armed, its watchdog off, no further from safe than it was found
    if held.watchdog_ms:
        p.set_watchdog(0, ramp_ms)
    sent = 0
    for codes in ramp_codes(held.codes, held.safe, step):
        p.set_codes(codes)
        sent += 1
        time.sleep(interval_s)
    p.set_watchdog(watchdog_ms, ramp_ms)  # nothing left for its ramp to do
    return sent
