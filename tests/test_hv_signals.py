"""A host process driving the emulated controller over a serial pty or USB (pyusb through
sim.usb_backend.PtyBackend), stopped by SIGTERM, SIGINT or SIGKILL
in the middle of its ramps: the electrodes never break a limit, and the mirror ends at safe_v
(by the host's own ramp, or after SIGKILL by the controller's watchdog)."""

import signal
import time

import numpy as np
import pytest

from drivers.dac import ChannelCalibration
from drivers.mirror import ElectrodeLayout
from drivers.safety_limits import SafetyLimits
from sim.electrode_audit import audit_outputs
from sim.hv_emulator import EmulatedHVController
from tests.hv_rig import start_host, wait_until

LAYOUT = ElectrodeLayout()
N = LAYOUT.n_electrodes
LIMITS = SafetyLimits(min_v=-250, max_v=250, max_neighbour_delta_v=150, max_step_v=50, step_interval_s=0.002)
CAL = ChannelCalibration.uniform(N, -300, 300)


def audit(emu) -> list[str]:
    lim = LIMITS
    return audit_outputs(
        emu.outputs, CAL.to_volts, lim.min_v, lim.max_v, lim.max_neighbour_delta_v, lim.max_step_v,
        np.array(LAYOUT.neighbours),
    )  # fmt: skip


def settings(watchdog_s: float = 3.0, moves: int = 200, transport: str = "serial") -> dict:
    return {
        "transport": transport,
        "limits": LIMITS.model_dump(),
        "options": {"timeout_s": 0.3, "watchdog_s": watchdog_s},  # short, to keep the test short
        "moves": moves,
        "seed": 1,
    }


@pytest.mark.parametrize(
    "signum, after_vectors, transport",
    [(signal.SIGTERM, 2, "serial"), (signal.SIGINT, 9, "serial"), (signal.SIGTERM, 5, "usb"),
     pytest.param(signal.SIGTERM, 9, "serial", marks=pytest.mark.slow),
     pytest.param(signal.SIGINT, 2, "serial", marks=pytest.mark.slow),
     pytest.param(signal.SIGINT, 7, "usb", marks=pytest.mark.slow)],
)  # fmt: skip
def test_a_signal_mid_ramp_ends_at_safe_within_the_limits(signum, after_vectors, transport):
    """The signal lands once the controller latched `after_vectors` of the host's ramps' vectors."""
    with EmulatedHVController(N, latency_s=0.01, jitter_s=0.005, baudrate=115200) as emu:
        host = start_host(emu.port, settings(transport=transport))
        assert wait_until(lambda: emu.frames_applied >= after_vectors, 30.0)
        host.send_signal(signum)
        out, err = host.communicate(timeout=60)
        assert "state known" in out, err[-2000:]
        assert host.returncode == {signal.SIGTERM: 143, signal.SIGINT: -signal.SIGINT}[signum]  # ended by it
        assert np.allclose(emu.volts(), LIMITS.safe_v, atol=0.01)
        assert not emu.armed  # and disarmed at close
        assert audit(emu) == []


@pytest.mark.slow  # seconds: the README's command stays under 3 min
@pytest.mark.parametrize("transport", ["serial", "usb"])
def test_after_sigkill_the_controller_watchdog_reaches_safe_by_itself(transport):
    watchdog_s = 0.8
    with EmulatedHVController(N, latency_s=0.01, baudrate=115200) as emu:
        host = start_host(emu.port, settings(watchdog_s=watchdog_s, moves=10_000, transport=transport))
        assert wait_until(lambda: emu.frames_applied >= 3, 30.0)  # armed, mid-ramp
        host.kill()
        host.wait(10)
        killed = time.monotonic()
        assert wait_until(lambda: emu.watchdog_fired_at is not None, 20.0)
        assert emu.watchdog_fired_at - killed <= watchdog_s + 2.0  # T, and the emulator thread's own delays
        assert wait_until(lambda: np.allclose(emu.volts(), LIMITS.safe_v, atol=0.01), 20.0)
        assert audit(emu) == []
