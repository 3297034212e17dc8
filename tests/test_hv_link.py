"""The HV controller link and the controller's own safety (protocol v2) against an emulator
with the timing of a real controller: latency, jitter, line time, late and stray replies, the
watchdog, firmware limits and arming, v1 controllers, unknown states."""

import logging
import time

import numpy as np
import pytest

from drivers.errors import DeviceFault, DeviceTimeout, OutOfRange
from drivers.hv_controller import HVController, HVControllerOptions
from drivers.hv_frames import NAK_ARMED, NAK_LENGTH, NAK_LIMIT, NAK_NOT_ARMED, NAK_VALUE, TABLE_PAIRS, TABLE_SCALARS
from drivers.hv_protocol import NakError
from drivers.mirror import ElectrodeLayout
from drivers.projection import project
from drivers.safety import SafeMirror, StateUnknown
from drivers.safety_limits import SafetyLimits
from sim.electrode_audit import audit_outputs
from sim.hv_emulator import EmulatedHVController
from tests.hv_rig import wait_until

LAYOUT = ElectrodeLayout()
N = LAYOUT.n_electrodes
PAIRS = np.array(LAYOUT.neighbours)
LIMITS = SafetyLimits(min_v=-250, max_v=250, max_neighbour_delta_v=150, max_step_v=50, step_interval_s=0.002)


def driver(emu, **kw) -> HVController:
    # generous against a loaded test machine; the campaign in bench/ runs the shipped defaults
    options = {"port": emu.port, "timeout_s": 0.5, "watchdog_s": 3.0} | kw
    return HVController(HVControllerOptions(**options), LAYOUT)


def audit(emu, hv, limits=LIMITS) -> list[str]:
    return audit_outputs(
        emu.outputs, hv.calibration.to_volts, limits.min_v, limits.max_v, limits.max_neighbour_delta_v,
        limits.max_step_v, PAIRS,
    )  # fmt: skip


def pattern(scale: float) -> np.ndarray:
    """An allowed vector with neighbours apart (a tilt across the mirror)."""
    x = np.cos(np.arange(N) * 0.7)
    return project(LIMITS.narrowed(600 / 65535), scale * x, PAIRS)


@pytest.mark.slow
@pytest.mark.parametrize("latency_s", [0.005, 0.2])
def test_a_slow_controller_with_jitter_stays_in_sync(latency_s):
    with EmulatedHVController(N, latency_s=latency_s, jitter_s=0.02, baudrate=115200, seed=3) as emu:
        with SafeMirror(driver(emu), LIMITS) as m:
            for scale in (60.0, -100.0):
                applied = m.apply(pattern(scale))
                assert np.allclose(emu.volts(), applied, atol=1e-9)  # host and controller agree
        assert np.allclose(emu.volts(), 0.0, atol=0.01)
        assert audit(emu, m.driver) == []


@pytest.mark.parametrize(
    "mode",
    ["no_reply"]
    + [
        pytest.param(m, marks=pytest.mark.slow)
        for m in ("late", "duplicate", "wrong_seq", "garbled", "short", "apply_silently")
    ],  # fmt: skip
)  # the slow ones: 1.4 s each, the README's command stays under 3 min
def test_stray_late_and_broken_replies_never_desynchronise_the_link(mode):
    with EmulatedHVController(N, latency_s=0.02, baudrate=115200) as emu:
        emu.late_s = 0.7  # beyond the host's timeout: it retries, then the late reply arrives
        hv = driver(emu)
        with SafeMirror(hv, LIMITS) as m:
            m.apply(np.full(N, 20.0))
            emu.misbehave(mode)
            m.apply(np.full(N, 40.0))
            # every later exchange reads its own reply, not the previous one's
            for v in (10.0, 30.0, -20.0):
                m.apply(np.full(N, v))
                assert np.allclose(hv.read_back(), v, atol=0.01) and np.allclose(emu.volts(), v, atol=0.01)
        assert audit(emu, hv) == []


@pytest.mark.slow
def test_a_controller_answering_after_its_timeout_is_answered_by_a_later_try():
    with EmulatedHVController(N, latency_s=0.35, baudrate=115200) as emu:
        hv = driver(emu, timeout_s=0.2)
        with SafeMirror(hv, LIMITS) as m:
            m.apply(np.full(N, 30.0))
            assert np.allclose(emu.volts(), 30.0, atol=0.01)
            assert hv.protocol.counters.stale_replies > 0  # the replies to the extra tries were drained
        assert audit(emu, hv) == []


def test_firmware_limits_are_installed_and_refuse_what_the_host_would():
    with EmulatedHVController(N) as emu:
        hv = driver(emu)
        with SafeMirror(hv, LIMITS):
            tables = hv.limit_tables()
            assert np.array_equal(emu.low, tables[1]) and np.array_equal(emu.high, tables[2])
            assert emu.max_step == tables[TABLE_SCALARS][0] and len(emu.pairs) == len(PAIRS)
            assert emu.armed and emu.watchdog_ms == round(hv.config.watchdog_s * 1000)
            # a host bug that bypasses the safety layer: the firmware refuses and applies nothing
            codes = hv.calibration.to_codes(np.full(N, 0.0))
            codes[0] = hv.calibration.to_codes(np.full(N, 120.0))[0]  # 120 V step, and 120 V to its neighbours
            before = emu.frames_applied
            with pytest.raises(NakError) as e:
                hv.protocol.set_codes(codes)
            assert e.value.code == NAK_LIMIT and emu.frames_applied == before
            too_high = hv.calibration.to_codes(np.full(N, 0.0))
            too_high[5] = hv.calibration.to_codes(np.full(N, 260.0))[5]
            with pytest.raises(OutOfRange):
                hv.protocol.set_codes(too_high)
        assert not emu.armed  # closed: disarmed


def test_per_channel_calibration_never_makes_the_firmware_refuse_an_allowed_vector():
    rng = np.random.default_rng(0)
    offsets = -300 + rng.uniform(-2, 2, N)
    slopes = 600 / 65535 * (1 + rng.uniform(-0.03, 0.03, N))
    with EmulatedHVController(N) as emu:
        hv = driver(emu, offset_v=offsets.tolist(), volts_per_code=slopes.tolist())
        limits = LIMITS.model_copy(update={"min_v": -240, "max_v": 240})
        with SafeMirror(hv, limits) as m:
            for _ in range(15):
                v = project(m.command_limits, rng.normal(0, 200, N), PAIRS)
                m.apply(v)  # would raise on any NAK
        assert audit(emu, hv, limits) == []


def test_limits_are_checked_on_what_the_dac_makes():
    with EmulatedHVController(N, bits=8) as emu:
        hv = driver(emu, dac_bits=8)
        lsb = 600 / 255
        with SafeMirror(hv, LIMITS) as m:
            v = np.zeros(N)
            i, j = PAIRS[0]
            v[i], v[j] = 74.0, -75.9  # 149.9 V apart: allowed, but not once rounded to 2.35 V codes
            assert abs(np.diff(hv.quantize(v)[[j, i]]))[0] > LIMITS.max_neighbour_delta_v
            with pytest.raises(OutOfRange, match="after rounding to DAC codes"):
                m.apply(v)
            m.apply(project(m.command_limits, v, PAIRS))  # the loop's projection is allowed after rounding
            m.apply(np.full(N, 200.0))
            assert audit(emu, hv) == [] and m.resolution_v == pytest.approx(lsb)


def test_watchdog_ramps_to_safe_when_the_host_goes_silent(caplog):
    with EmulatedHVController(N) as emu:
        hv = driver(emu, timeout_s=0.3, watchdog_s=1.0)
        m = SafeMirror(hv, LIMITS).open()
        m.apply(pattern(200.0))
        hv.heartbeat.stop()  # the host hangs: nothing more reaches the controller
        assert wait_until(lambda: emu.watchdog_fired_at is not None, 10.0)
        assert wait_until(lambda: np.allclose(emu.volts(), 0.0, atol=0.01), 10.0)
        assert emu.faults & (1 << 4) and not emu.armed
        assert audit(emu, hv) == []
        # the next SET is refused, and says why
        with pytest.raises(DeviceFault, match="watchdog expired"):
            m.apply(np.full(N, 10.0))
        assert m.last_applied is not None and np.allclose(m.last_applied, 0.0, atol=0.01)  # read back
        hv.close()
        # the next host is told, clears it and arms again
        with caplog.at_level(logging.WARNING), SafeMirror(driver(emu), LIMITS) as m2:
            m2.apply(np.full(N, 10.0))
        assert "watchdog expired" in caplog.text


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_heartbeats_keep_an_idle_link_armed():
    with EmulatedHVController(N, latency_s=0.02) as emu:
        hv = driver(emu, watchdog_s=1.5)
        with SafeMirror(hv, LIMITS):
            assert wait_until(lambda: hv.heartbeat.beats >= 3, 10.0)
            assert emu.armed and emu.watchdog_fired_at is None


def test_a_fault_while_running_is_named_and_the_controller_ramps_itself_safe():
    with EmulatedHVController(N) as emu:
        hv = driver(emu)
        with SafeMirror(hv, LIMITS) as m:
            m.apply(pattern(150.0))
            emu.raise_fault(3, now=time.monotonic())  # interlock opens
            with pytest.raises(DeviceFault, match="interlock open"):
                m.apply(pattern(160.0))
            assert wait_until(lambda: np.allclose(emu.volts(), 0.0, atol=0.01), 10.0)
        assert audit(emu, hv) == []


@pytest.mark.parametrize("bits", [0b1000_0000, 0b0000_1000])
def test_any_fault_refuses_to_open(bits):
    with EmulatedHVController(N, fault_bits=bits) as emu:
        with pytest.raises(DeviceFault, match="unknown fault bit 7|interlock open"):
            SafeMirror(driver(emu), LIMITS).open()
        assert emu.frames_applied == 0


def test_a_v1_controller_is_refused_unless_the_config_accepts_it():
    with EmulatedHVController(N, version=1) as emu:
        with pytest.raises(DeviceFault, match="allow_no_watchdog"):
            SafeMirror(driver(emu), LIMITS).open()
        hv = driver(emu, allow_no_watchdog=True)
        with SafeMirror(hv, LIMITS) as m:
            m.apply(np.full(N, 30.0))
            assert hv.safety_report()["watchdog_s"] is None and not hv.safety_report()["firmware_limits"]


def test_open_ramps_an_unsafe_held_state_to_safe_in_small_steps():
    with EmulatedHVController(N, version=1) as emu:
        hv = driver(emu, allow_no_watchdog=True)
        i, j = PAIRS[0]
        held = hv.calibration.to_codes(np.zeros(N))
        held[i], held[j] = hv.calibration.to_codes(np.full(N, 290.0))[i], hv.calibration.to_codes(np.full(N, -290.0))[j]
        emu.codes = held
        emu.outputs = [(0.0, held.copy())]
        with SafeMirror(hv, LIMITS) as m:
            assert np.allclose(m.applied(), 0.0, atol=0.01)
        volts = [hv.calibration.to_volts(c) for _, c in emu.outputs]
        steps = [float(np.max(np.abs(b - a))) for a, b in zip(volts, volts[1:], strict=False)]
        assert max(steps) <= LIMITS.max_step_v + 1e-6 and len(steps) >= 6  # 290 V in <= 50 V steps
        excess = [LIMITS.excess(v, PAIRS) for v in volts]
        assert all(b <= a + 600 / 65535 for a, b in zip(excess, excess[1:], strict=False))  # never worse


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_an_unconfirmed_write_leaves_the_state_unknown_until_read_back():
    with EmulatedHVController(N) as emu:
        hv = driver(emu, retries=0, watchdog_s=10.0)
        with SafeMirror(hv, LIMITS) as m:
            m.apply(np.full(N, 40.0))
            hv.heartbeat.stop()  # its frames would take the misbehaviours meant for the mirror's
            emu.misbehave("no_reply", times=3)  # the SET, its read-back and the recovery's read-back
            with pytest.raises(DeviceTimeout, match="state is unknown"):
                m.apply(np.full(N, 80.0))
            assert m.last_applied is None and m.status()["state"] == "unknown"
            before = emu.frames_applied
            emu.misbehave("no_reply")
            with pytest.raises(StateUnknown):
                m.apply(np.full(N, 0.0))  # nothing moves while nothing can be read
            assert emu.frames_applied == before
            m.apply(np.full(N, 30.0))  # a read-back answers: the ramp starts where the mirror is
            assert m.status()["state"] == "known"
        assert audit(emu, hv) == []


def test_a_disarmed_controller_refuses_sets_and_says_so():
    with EmulatedHVController(N) as emu:
        hv = driver(emu)
        hv.open()
        hv.protocol.arm(False)
        with pytest.raises(DeviceFault, match="not armed"):
            hv.write(np.full(N, 1.0))
        with pytest.raises(NakError) as e:
            hv.protocol.set_codes(hv.calibration.to_codes(np.zeros(N)))
        assert e.value.code == NAK_NOT_ARMED
        hv.close()


def test_a_controller_left_armed_by_a_dead_host_is_brought_to_safe_by_the_next(caplog):
    with EmulatedHVController(N) as emu:
        first = driver(emu)
        m = SafeMirror(first, LIMITS).open()
        m.apply(pattern(180.0))
        first.heartbeat.stop()
        first.transport.close()  # the host dies before its watchdog expires: still armed, at 180 V
        assert emu.armed
        with caplog.at_level(logging.WARNING), SafeMirror(driver(emu), LIMITS) as m2:
            assert np.allclose(m2.applied(), 0.0, atol=0.01)
        assert "still armed at open" in caplog.text
        assert audit(emu, first) == []


def test_every_refusal_of_a_limit_table_changes_nothing():
    with EmulatedHVController(N) as emu:
        hv = driver(emu)
        hv.open()
        held = hv.protocol.read_table(TABLE_SCALARS, 3)
        with pytest.raises(NakError) as e:  # armed: tables are frozen
            hv.protocol.set_table(TABLE_SCALARS, [1, 1])
        assert e.value.code == NAK_ARMED
        hv.protocol.arm(False)
        for table, values, code in [
            (TABLE_SCALARS, [5], NAK_LENGTH),  # two words expected
            (TABLE_SCALARS, [0, 10], NAK_VALUE),  # a zero step
            (TABLE_PAIRS, [(3 << 8) | 3], NAK_VALUE),  # an electrode paired with itself
            (9, [1], NAK_VALUE),  # no such table
        ]:
            with pytest.raises(NakError) as e:
                hv.protocol.set_table(table, values)
            assert e.value.code == code
        assert np.array_equal(hv.protocol.read_table(TABLE_SCALARS, 3), held)
        hv.close()
