"""A host process for signal trials: drives a mirror through the safety layer over a serial port or USB.

    python -m sim.hv_host PORT SETTINGS_JSON

SETTINGS_JSON: {"limits": {...SafetyLimits}, "options": {...HVControllerOptions}, "seed": 0,
"moves": 40, "transport": "serial" | "usb", "hang_after": null}.  With "usb" the real USB
transport (pyusb) reaches the emulator on PORT through `sim.usb_backend.PtyBackend`.  Prints
"ready" once the mirror is open, then ramps between random allowed vectors; the parent sends
SIGTERM, SIGINT or SIGKILL at a time of its choosing.  With "hang_after": k the control path
hangs after k moves ("hung" printed): the process and its heartbeat thread live on, nothing
calls the mirror.  On exit it prints the safety layer's last word: "state known" or "state
unknown: <why>"; an open refused because another process holds the device prints "busy: <why>".
"""

from __future__ import annotations

import json
import sys
import threading

import numpy as np

from drivers import exit_hooks
from drivers.hv_controller import HVController, HVControllerOptions
from drivers.mirror import ElectrodeLayout
from drivers.ownership import DeviceBusy
from drivers.projection import project
from drivers.safety import SafeMirror
from drivers.safety_limits import SafetyLimits


def driver(port: str, settings: dict, layout: ElectrodeLayout) -> HVController:
    options = settings.get("options", {})
    if settings.get("transport", "serial") == "usb":
        from drivers.transports import UsbTransport

        from .usb_backend import PID, VID, PtyBackend

        transport = UsbTransport(VID, PID, backend=PtyBackend(port))
        return HVController(HVControllerOptions(transport="usb", **options), layout, transport=transport)
    return HVController(HVControllerOptions(port=port, **options), layout)


def main(port: str, settings: dict) -> int:
    limits = SafetyLimits(**settings.get("limits", {}))
    layout = ElectrodeLayout()
    try:
        mirror = SafeMirror(driver(port, settings, layout), limits)
        mirror.open()
    except DeviceBusy as e:
        print(f"busy: {e}", flush=True)
        return 3
    rng = np.random.default_rng(settings.get("seed", 0))
    hang_after = settings.get("hang_after")
    try:
        print("ready", flush=True)
        for k in range(settings.get("moves", 40)):
            if hang_after is not None and k == hang_after:
                print("hung", flush=True)
                threading.Event().wait()  # a deadlock: this thread never speaks to the mirror again
            target = project(mirror.command_limits, rng.normal(0, limits.max_v, mirror.n_electrodes), mirror.neighbours)
            mirror.apply(target, "trial")
    finally:
        mirror.close()
        print("state known" if mirror.unknown in (None, "closed") else f"state unknown: {mirror.unknown}", flush=True)
    return 0


if __name__ == "__main__":
    exit_hooks.install_signal_handlers()  # an entry point: SIGTERM/SIGINT unwind, the mirror ramps to safe
    sys.exit(main(sys.argv[1], json.loads(sys.argv[2])))
