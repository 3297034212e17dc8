"""The host killed (SIGKILL, power loss) in the middle of its open handshake, and a controller that resets
mid-session: each ends within the limits and at safe, judged from the emulated controller's side
(docs/hv_protocol.md, "Opening and closing")."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from drivers.errors import DeviceFault
from drivers.hv_controller import HVController, HVControllerOptions
from drivers.hv_frames import SET, encode_request
from drivers.mirror import ElectrodeLayout
from drivers.safety import SafeMirror
from drivers.safety_limits import SafetyLimits
from sim.electrode_audit import audit_outputs
from sim.hv_emulator import EmulatedHVController
from tests.hv_rig import CAL, ROOT, left_armed, wait_until

LAYOUT = ElectrodeLayout()
N = LAYOUT.n_electrodes
PAIRS = np.array(LAYOUT.neighbours)
LSB_V = CAL.lsb_v
LIMITS = SafetyLimits(min_v=-250, max_v=250, max_neighbour_delta_v=150, max_step_v=50, step_interval_s=0.002)
WATCHDOG_S = 0.8


def breaches(emu) -> list[str]:
    """Beyond one DAC LSB of this host's absolute, neighbour and step limits (power-cycle discharges apart)."""
    with emu.lock:
        outputs = list(emu.outputs)
    return audit_outputs(outputs, CAL.to_volts, -250, 250, 150, 50, PAIRS, tolerance_v=LSB_V)


def killed_at_request(emu, k: int) -> int:
    """Start a host and SIGKILL it as the controller handles its k-th request; its return code."""
    settings = {"limits": LIMITS.model_dump(), "options": {"timeout_s": 0.3, "watchdog_s": WATCHDOG_S}, "moves": 5}
    pid: list[int] = []
    emu.on_request = lambda n: n == k and pid and os.kill(pid[0], signal.SIGKILL)
    host = subprocess.Popen([sys.executable, "-m", "sim.hv_host", emu.port, json.dumps(settings)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    pid.append(host.pid)
    host.communicate(timeout=120)
    emu.on_request = None
    return host.returncode


def peak_v(emu) -> float:
    return float(np.abs(emu.volts()).max())


@pytest.mark.parametrize("k", [12, pytest.param(2, marks=pytest.mark.slow), pytest.param(7, marks=pytest.mark.slow)])
def test_sigkill_during_the_open_of_a_fresh_controller_ends_at_safe(k):
    with EmulatedHVController(N, latency_s=0.01) as emu:
        assert killed_at_request(emu, k) == -signal.SIGKILL
        assert wait_until(lambda: not emu.armed and not emu.ramping, 30.0)  # never armed, or its watchdog fired
        assert np.allclose(emu.volts(), 0.0, atol=0.01)
        assert breaches(emu) == []


@pytest.mark.parametrize("k", [9, *(pytest.param(k, marks=pytest.mark.slow) for k in (4, 14, 20))])
def test_sigkill_while_bringing_down_an_inherited_state_is_never_worse_and_the_next_host_finishes(k):
    """Left armed at 250 V with loose tables: a kill before its end leaves it armed, no higher, watchdog
    off (its loose ramp never runs); the next host brings it down in steps; nothing jumps."""
    with EmulatedHVController(N, latency_s=0.01) as emu:
        left_armed(emu, np.full(N, 250.0))
        assert killed_at_request(emu, k) == -signal.SIGKILL
        assert wait_until(lambda: not emu.ramping, 30.0)
        assert (
            emu.armed
            and emu.watchdog_ms == 0
            and peak_v(emu) <= 250.0 + LSB_V
            or (not emu.armed and np.allclose(emu.volts(), 0.0, atol=0.01))
        )
        with SafeMirror(HVController(HVControllerOptions(port=emu.port, timeout_s=0.3, watchdog_s=2.0)), LIMITS):
            pass
        assert np.allclose(emu.volts(), 0.0, atol=0.01) and not emu.armed
        assert breaches(emu) == []


@pytest.mark.slow
@pytest.mark.parametrize("inherited", [False, True])
def test_sigkill_at_every_request_of_the_open(inherited):
    for k in range(1, 30):
        with EmulatedHVController(N, latency_s=0.01) as emu:
            if inherited:
                left_armed(emu, np.full(N, 250.0))
            killed_at_request(emu, k)
            assert wait_until(lambda e=emu: not e.ramping and (not e.armed or e.watchdog_ms == 0), 30.0), k
            assert breaches(emu) == [], (k, breaches(emu)[:2])
            assert peak_v(emu) <= 250.0 + LSB_V


def test_power_loss_mid_frame_applies_nothing_and_the_watchdog_ends_at_safe():
    with EmulatedHVController(N, latency_s=0.005) as emu:
        hv = HVController(HVControllerOptions(port=emu.port, timeout_s=0.3, watchdog_s=WATCHDOG_S), LAYOUT)
        mirror = SafeMirror(hv, LIMITS).open()
        mirror.apply(np.full(N, 100.0))
        applied = emu.frames_applied
        # the host loses power: its heartbeat and link stop, half a SET frame already on the line
        hv.heartbeat.stop()
        frame = encode_request(SET, 99, N, CAL.to_codes(np.full(N, 150.0)))
        hv.transport.write(frame[: len(frame) // 2])
        hv.transport.close()
        assert wait_until(lambda: emu.watchdog_fired_at is not None, 30.0)
        assert wait_until(lambda: np.allclose(emu.volts(), 0.0, atol=0.01), 30.0)
        assert emu.frames_applied == applied  # the half frame was dropped, never latched
        assert breaches(emu) == []


def test_a_controller_reset_mid_session_is_said_and_never_rearmed_behind_the_hosts_back():
    with EmulatedHVController(N, latency_s=0.005) as emu:
        hv = HVController(HVControllerOptions(port=emu.port, timeout_s=0.3, watchdog_s=2.0), LAYOUT)
        with SafeMirror(hv, LIMITS) as mirror:
            mirror.apply(np.full(N, 150.0))
            emu.power_cycle(time.monotonic())
            latched = emu.frames_applied
            with pytest.raises(DeviceFault, match="reset \\(power-on reset\\) since it was opened"):
                mirror.apply(np.full(N, 160.0))
            with pytest.raises(DeviceFault, match="reset"):
                mirror.apply(np.full(N, 10.0))
            assert np.allclose(mirror.applied(), 0.0, atol=0.01)  # read back after the refusal: discharged
            assert emu.frames_applied == latched and not emu.armed
            assert hv.safety_report()["armed"] is False
        # a new open, with its whole handshake, arms it again under this host's tables
        with SafeMirror(HVController(HVControllerOptions(port=emu.port, timeout_s=0.3, watchdog_s=2.0)), LIMITS) as m:
            m.apply(np.full(N, 40.0))
            assert np.allclose(emu.volts(), 40.0, atol=0.01) and emu.watchdog_ms == 2000
        reset = emu.resets[0]
        after = [(t, c) for t, c in emu.outputs if t > reset]
        assert audit_outputs(after, CAL.to_volts, -250, 250, 150, 50, PAIRS, tolerance_v=LSB_V) == []
