"""A host process for signal trials: drives a mirror through the safety layer over a serial port.

    python -m sim.hv_host PORT SETTINGS_JSON

SETTINGS_JSON: {"limits": {...SafetyLimits}, "options": {...HVControllerConfig}, "seed": 0,
"moves": 40}.  Prints "ready" once the mirror is open, then ramps between random allowed
vectors; the parent sends SIGTERM, SIGINT or SIGKILL at a time of its choosing.  On exit it
prints the safety layer's last word: "state known" or "state unknown: <why>".
"""

from __future__ import annotations

import json
import sys

import numpy as np

from drivers import exit_hooks
from drivers.hv_controller import HVController, HVControllerConfig
from drivers.mirror import ElectrodeLayout
from drivers.safety import SafeMirror, SafetyLimits


def main(port: str, settings: dict) -> int:
    limits = SafetyLimits(**settings.get("limits", {}))
    layout = ElectrodeLayout()
    hv = HVController(HVControllerConfig(port=port, **settings.get("options", {})), layout)
    mirror = SafeMirror(hv, limits)
    rng = np.random.default_rng(settings.get("seed", 0))
    try:
        with mirror:
            print("ready", flush=True)
            for _ in range(settings.get("moves", 40)):
                target = mirror.command_limits.project(
                    rng.normal(0, limits.max_v, mirror.n_electrodes), mirror.neighbours
                )
                mirror.apply(target, "trial")
    finally:
        print("state known" if mirror.unknown in (None, "closed") else f"state unknown: {mirror.unknown}", flush=True)
    return 0


if __name__ == "__main__":
    exit_hooks.install_signal_handlers()  # an entry point: SIGTERM/SIGINT unwind, the mirror ramps to safe
    sys.exit(main(sys.argv[1], json.loads(sys.argv[2])))
