"""The serial HV controller driver against an emulated controller on a pseudo-terminal."""

import numpy as np
import pytest

from drivers.dac import ChannelCalibration
from drivers.errors import DeviceDisconnected, DeviceFault, DeviceTimeout, OutOfRange
from drivers.hv_controller import HVController, HVControllerOptions
from drivers.hv_frames import SET, crc16, encode_request
from drivers.mirror import ElectrodeLayout
from drivers.safety import SafeMirror
from drivers.safety_limits import SafetyLimits
from sim.hv_emulator import EmulatedHVController

LAYOUT = ElectrodeLayout()
N = LAYOUT.n_electrodes


@pytest.fixture
def emulator():
    with EmulatedHVController(N) as emu:
        yield emu


def driver(emu, **kw):
    return HVController(HVControllerOptions(port=emu.port, timeout_s=0.1, **kw), LAYOUT)


def test_crc_and_frame_layout():
    assert crc16(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE check value
    frame = encode_request(SET, 7, 2, np.array([1, 0xABCD]))
    assert frame[:4] == bytes([0xA5, SET, 7, 2]) and frame[4:8] == bytes([0, 1, 0xAB, 0xCD])
    assert int.from_bytes(frame[-2:], "big") == crc16(frame[1:-2])


def test_write_read_back_and_calibration(emulator):
    with driver(emulator) as hv:
        assert hv.status()["faults"] == []
        v = np.linspace(-250, 250, N)
        hv.write(v)
        step = 600 / 65535
        assert np.allclose(hv.read_back(), v, atol=step / 2 + 1e-9)
        assert np.allclose(emulator.volts(), v, atol=step / 2 + 1e-9) and emulator.frames_applied == 1


def test_per_channel_calibration_is_used(emulator):
    offsets, slopes = np.full(N, -200.0), np.full(N, 400.0 / 65535)
    slopes[0] *= 0.5
    with driver(emulator, offset_v=offsets.tolist(), volts_per_code=slopes.tolist()) as hv:
        assert hv.voltage_range == (-200.0, pytest.approx(0.0, abs=1e-3))  # channel 0 reaches only 0 V
        hv.write(np.full(N, -100.0))
        assert emulator.codes[0] == 2 * emulator.codes[1]


@pytest.mark.parametrize("mode", ["no_reply", "nak_checksum", "nak_busy", "garbled", "short"])
def test_transient_faults_are_retried(emulator, mode):
    with driver(emulator, retries=2) as hv:
        emulator.misbehave(mode, times=2)
        hv.write(np.full(N, 10.0))
        assert np.allclose(hv.read_back(), 10.0, atol=0.01)


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_unanswered_set_raises_and_says_it_was_not_applied(emulator):
    with driver(emulator, retries=1) as hv:
        hv.write(np.full(N, 5.0))
        emulator.misbehave("no_reply", times=2)  # both tries of the SET; the read-back answers
        with pytest.raises(DeviceTimeout, match="after 2 tries.*did not apply"):
            hv.write(np.full(N, 20.0))
        assert np.allclose(emulator.volts(), 5.0, atol=0.01)
        emulator.misbehave("no_reply", times=4)  # the read-back fails as well
        with pytest.raises(DeviceTimeout, match="state is unknown"):
            hv.write(np.full(N, 20.0))


@pytest.mark.parametrize("mode", ["garbled", "short"])
def test_applied_frame_with_a_bad_answer_is_confirmed_by_read_back(emulator, mode, caplog):
    with driver(emulator, retries=1) as hv:
        emulator.misbehave(mode, times=2)
        hv.write(np.full(N, 20.0))
        assert np.allclose(emulator.volts(), 20.0, atol=0.01)
        assert "read-back shows the whole vector applied" in caplog.text


def test_applied_without_answer_is_found_by_read_back(emulator):
    with driver(emulator, retries=0) as hv:
        emulator.misbehave("apply_silently")
        hv.write(np.full(N, 42.0))  # the SET timed out, the read-back shows it applied whole
        assert np.allclose(emulator.volts(), 42.0, atol=0.01)


def test_nak_fault_is_not_retried(emulator):
    with driver(emulator, retries=3) as hv:
        emulator.misbehave("nak_fault")
        before = emulator.requests
        with pytest.raises(DeviceFault, match="controller fault"):
            hv.write(np.full(N, 1.0))
        assert emulator.requests - before == 2  # the SET once, then the read-back


def test_wrong_echo_is_checked_by_read_back(emulator, caplog):
    with driver(emulator, retries=0) as hv:
        emulator.misbehave("bad_echo")
        hv.write(np.full(N, 3.0))  # the echo differs, the read-back shows the vector whole
        assert "latched other codes" in caplog.text and np.allclose(emulator.volts(), 3.0, atol=0.01)


def test_fault_status_refuses_to_open():
    with EmulatedHVController(N, fault_bits=0b0010) as emu:
        with pytest.raises(DeviceFault, match="HV supply fault"):
            driver(emu).open()


def test_disconnect_mid_frame_is_reported(emulator):
    hv = driver(emulator, retries=2)
    hv.open()
    emulator.misbehave("disconnect")
    with pytest.raises((DeviceDisconnected, DeviceTimeout)):
        hv.write(np.full(N, 7.0))
    with pytest.raises((DeviceDisconnected, DeviceTimeout)):
        hv.read_back()
    hv.close()


def test_missing_port_is_a_clear_error():
    with pytest.raises(DeviceDisconnected, match="cannot open serial port /dev/does-not-exist"):
        HVController(HVControllerOptions(port="/dev/does-not-exist"), LAYOUT).open()


def test_out_of_dac_range_is_refused_before_sending(emulator):
    with driver(emulator) as hv:
        before = emulator.requests
        with pytest.raises(OutOfRange, match="DAC range"):
            hv.write(np.full(N, 400.0))
        assert emulator.requests == before
    cal = ChannelCalibration.uniform(2, -1, 1, bits=8)
    assert list(cal.to_codes(np.array([-1.0, 1.0]))) == [0, 255]


def test_safety_layer_ramps_through_the_real_driver(emulator):
    seen = []
    emulator.on_apply = lambda codes: seen.append(codes.copy())
    limits = SafetyLimits(max_step_v=40, step_interval_s=0)
    with SafeMirror(driver(emulator), limits) as mirror:
        mirror.apply(np.full(N, 100.0))
        assert len(seen) == 3  # 0 -> 100 V in steps of at most 40 V
        steps = np.diff([ChannelCalibration.uniform(N, -300, 300).to_volts(c)[0] for c in seen])
        assert np.all(np.abs(steps) <= 40 + 0.01)
    assert np.allclose(emulator.volts(), 0.0, atol=0.01)  # closed -> ramped to safe
