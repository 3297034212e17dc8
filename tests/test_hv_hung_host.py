"""A host whose control path hangs while its process lives: the heartbeat stops with the lease, and the
controller's watchdog ramps the mirror to safe (judged from the emulated controller's side)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from drivers.hv_controller import HVController, HVControllerOptions
from drivers.mirror import ElectrodeLayout
from drivers.safety import SafeMirror
from drivers.safety_limits import SafetyLimits
from sim.electrode_audit import audit_outputs
from sim.hv_emulator import EmulatedHVController
from tests.hv_rig import CAL, wait_until

LAYOUT = ElectrodeLayout()
N = LAYOUT.n_electrodes
WATCHDOG_S = 0.7


def limits(lease_s: float) -> SafetyLimits:
    return SafetyLimits(min_v=-250, max_v=250, max_neighbour_delta_v=150, max_step_v=50, step_interval_s=0.002,
                        lease_s=lease_s)  # fmt: skip


def driver(emu) -> HVController:
    return HVController(HVControllerOptions(port=emu.port, timeout_s=0.3, watchdog_s=WATCHDOG_S), LAYOUT)


def test_a_hung_control_path_ends_at_safe_though_the_heartbeat_thread_lives():
    lim = limits(lease_s=0.5)
    with EmulatedHVController(N, latency_s=0.005) as emu:
        hv = driver(emu)
        mirror = SafeMirror(hv, lim).open()
        try:
            mirror.apply(np.full(N, 120.0), "before the hang")
            last_write = time.monotonic()
            # the control path hangs here (it never speaks to the mirror again); the process and the
            # heartbeat thread live on
            assert wait_until(lambda: emu.watchdog_fired_at is not None, 30.0)
            assert emu.watchdog_fired_at - last_write >= lim.lease_s  # the lease ran out first, then the watchdog
            assert hv.heartbeat._thread.is_alive() and hv.heartbeat.lapsed
            assert hv.safety_report()["heartbeat_lapsed"] is True
            assert wait_until(lambda: np.allclose(emu.volts(), lim.safe_v, atol=0.01), 30.0)
        finally:
            mirror.close()
        pairs = np.array(LAYOUT.neighbours)
        assert audit_outputs(emu.outputs, CAL.to_volts, -250, 250, 150, 50 + CAL.lsb_v, pairs) == []


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_a_control_path_that_vouches_keeps_the_mirror_where_it_put_it():
    """Renewals every 0.1 s against a 3 s lease: the watchdog never fires while the path speaks, even idle."""
    lim = limits(lease_s=3.0)
    with EmulatedHVController(N, latency_s=0.005) as emu, SafeMirror(driver(emu), lim) as mirror:
        mirror.apply(np.full(N, 60.0), "set")
        stop = time.monotonic() + 3 * WATCHDOG_S
        while time.monotonic() < stop:
            mirror.alive()
            time.sleep(0.1)
        assert emu.watchdog_fired_at is None and emu.armed
        assert np.allclose(emu.volts(), 60.0, atol=0.01)


@pytest.mark.slow
def test_a_bounded_computation_holds_the_lease_for_its_length_only():
    lim = limits(lease_s=0.3)
    with EmulatedHVController(N, latency_s=0.005) as emu, SafeMirror(driver(emu), lim) as mirror:
        mirror.apply(np.full(N, 60.0), "set")
        done = threading.Event()
        with mirror.hold(60.0):  # a reconstruction: no renewals on its way
            done.wait(2 * WATCHDOG_S)
            assert emu.watchdog_fired_at is None and emu.armed
        # the hold has ended and nobody renews: the lease lapses after lease_s, then the watchdog
        assert wait_until(lambda: emu.watchdog_fired_at is not None, 30.0)
