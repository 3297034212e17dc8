"""The HV controller over raw USB bulk endpoints, through pyusb with a fake backend."""

import numpy as np
import pytest

from drivers.errors import DeviceDisconnected, DeviceTimeout
from drivers.hv_controller import HVController, HVControllerOptions
from drivers.mirror import ElectrodeLayout
from drivers.transports import UsbTransport
from sim.hv_emulator import HVControllerEngine
from sim.usb_backend import PID, VID, EngineBackend

N = ElectrodeLayout().n_electrodes


@pytest.fixture
def fake():
    return EngineBackend(HVControllerEngine(N))


def controller(fake, **kw):
    transport = UsbTransport(VID, PID, backend=fake)
    return HVController(HVControllerOptions(transport="usb", timeout_s=0.05, **kw), transport=transport)


def test_usb_bulk_round_trip_in_packets(fake):
    with controller(fake) as hv:
        v = np.linspace(-100, 100, N)
        hv.write(v)  # 49 channels: the reply spans two 64-byte packets
        assert np.allclose(hv.read_back(), v, atol=0.01)
        assert fake.engine.frames_applied == 1
    assert fake.claimed == set()


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_usb_retries_and_timeouts(fake):
    with controller(fake, retries=1) as hv:
        fake.engine.misbehave("no_reply", times=1)
        hv.write(np.full(N, 12.0))
        fake.engine.misbehave("no_reply", times=4)
        with pytest.raises(DeviceTimeout, match="state is unknown"):
            hv.write(np.full(N, 13.0))


def test_usb_unplugged_is_a_disconnect(fake):
    with controller(fake) as hv:
        fake.unplugged = True
        with pytest.raises(DeviceDisconnected, match="device gone"):
            hv.write(np.full(N, 1.0))


def test_usb_device_absent():
    class Empty(EngineBackend):
        def enumerate_devices(self):
            return iter(())

    with pytest.raises(DeviceDisconnected, match="no USB device 0483:5740"):
        UsbTransport(VID, PID, backend=Empty(HVControllerEngine(N)))
