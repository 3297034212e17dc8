"""Opening a controller that an earlier host left armed: never worse than it was left, judged from the
controller's side (every vector the emulated controller latched or ramped through, docs/hv_protocol.md)."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from drivers.errors import DeviceFault
from drivers.hv_controller import HVController, HVControllerOptions
from drivers.mirror import ElectrodeLayout
from drivers.safety import SafeMirror
from drivers.safety_limits import SafetyLimits
from sim.electrode_audit import audit_outputs
from sim.hv_emulator import EmulatedHVController
from tests.hv_rig import CAL, left_armed

LAYOUT = ElectrodeLayout()
N = LAYOUT.n_electrodes
PAIRS = np.array(LAYOUT.neighbours)
LIMITS = SafetyLimits(min_v=-250, max_v=250, max_neighbour_delta_v=150, max_step_v=50, step_interval_s=0.002)
LSB_V = CAL.lsb_v


def driver(emu) -> HVController:
    return HVController(HVControllerOptions(port=emu.port, timeout_s=0.5, watchdog_s=3.0), LAYOUT)


def steps_v(emu: EmulatedHVController) -> np.ndarray:
    v = np.array([CAL.to_volts(c) for _, c in emu.outputs])
    return np.abs(np.diff(v, axis=0)).max(axis=1)


def test_armed_at_250_v_with_the_power_up_tables_comes_down_in_this_hosts_steps(caplog):
    with EmulatedHVController(N) as emu:
        left_armed(emu, np.full(N, 250.0))
        with caplog.at_level(logging.WARNING), SafeMirror(driver(emu), LIMITS) as m:
            assert np.allclose(m.applied(), 0.0, atol=0.01)
        assert "brought there in this host's steps" in caplog.text
        breaches = audit_outputs(emu.outputs, CAL.to_volts, -250, 250, 150, 50 + LSB_V, PAIRS)
        assert breaches == [], breaches[:3]
        assert len(emu.outputs) >= 6  # 250 V to 0 V in five steps of at most 50 V, not one
        assert np.allclose(emu.volts(), 0.0, atol=0.01) and not emu.armed


def test_outputs_beyond_this_hosts_window_break_it_less_at_every_step():
    volts = 280.0 * np.cos(np.arange(N) * 0.7)  # beyond the host's 250 V and its neighbour limit
    with EmulatedHVController(N) as emu:
        left_armed(emu, volts)
        with SafeMirror(driver(emu), LIMITS):
            pass
        assert steps_v(emu).max() <= 50 + LSB_V
        peaks = [float(np.abs(CAL.to_volts(c)).max()) for _, c in emu.outputs]
        assert all(b <= a + LSB_V for a, b in zip(peaks, peaks[1:], strict=False))  # never further out
        assert np.allclose(emu.volts(), 0.0, atol=0.01)


def test_safe_codes_outside_this_hosts_window_are_refused_and_nothing_moves():
    with EmulatedHVController(N) as emu:
        left_armed(emu, np.full(N, 100.0), safe_v=280.0)  # its disarm ramp would end at 280 V
        with pytest.raises(DeviceFault, match="safe codes outside this host's limits"):
            SafeMirror(driver(emu), LIMITS).open()
        assert len(emu.outputs) == 1 and emu.armed  # left as found


def test_a_controller_armed_under_this_hosts_tables_is_disarmed_by_its_own_ramp():
    """Tables as tight as this host's: the firmware's ramp keeps them, nothing to do first."""
    with EmulatedHVController(N) as emu:
        first = driver(emu)
        m = SafeMirror(first, LIMITS).open()
        m.apply(np.full(N, 200.0))
        first.heartbeat.stop()
        first.transport.close()  # the host dies armed at 200 V, its tables installed
        with emu.lock:
            emu.outputs = [(0.0, emu.codes.copy())]
        with SafeMirror(driver(emu), LIMITS):
            pass
        assert steps_v(emu).max() <= 50 + LSB_V
        assert np.allclose(emu.volts(), 0.0, atol=0.01)


def test_a_firmware_ramp_running_at_open_is_waited_for_and_said(caplog):
    with EmulatedHVController(N) as emu:
        with emu.lock:
            emu.codes = CAL.to_codes(np.full(N, 40.0))
            emu.safe = CAL.to_codes(np.zeros(N))
            emu.max_step = int(round(10.0 / LSB_V))  # its own ramp: 10 V a step, every 20 ms
            emu.ramp_interval_ms, emu.faults, emu.armed = 20, 0, True
            emu._disarm(time.monotonic())
        assert emu.ramping
        with caplog.at_level(logging.WARNING), SafeMirror(driver(emu), LIMITS):
            pass
        assert "firmware ramp was running at open" in caplog.text
        assert np.allclose(emu.volts(), 0.0, atol=0.01)
