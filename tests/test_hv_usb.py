"""The HV controller over raw USB bulk endpoints, through pyusb with a fake backend."""

import array
import errno
from types import SimpleNamespace

import numpy as np
import pytest
import usb.backend
import usb.core

from drivers.errors import DeviceDisconnected, DeviceTimeout
from drivers.hv_controller import HVController, HVControllerConfig
from drivers.mirror import ElectrodeLayout
from drivers.transports import UsbTransport
from sim.hv_emulator import HVControllerEngine

VID, PID = 0x0483, 0x5740
EP_OUT, EP_IN, PACKET = 0x01, 0x81, 64
N = ElectrodeLayout().n_electrodes


class FakeBackend(usb.backend.IBackend):
    """One USB device whose bulk endpoints feed an HVControllerEngine; can be unplugged."""

    def __init__(self, engine: HVControllerEngine) -> None:
        self.engine = engine
        self.pending = b""
        self.unplugged = False
        self.claimed: set[int] = set()

    def enumerate_devices(self):
        yield "dev0"

    def get_device_descriptor(self, dev):
        return SimpleNamespace(
            bLength=18, bDescriptorType=1, bcdUSB=0x200, bDeviceClass=0xFF, bDeviceSubClass=0, bDeviceProtocol=0,
            bMaxPacketSize0=64, idVendor=VID, idProduct=PID, bcdDevice=0x100, iManufacturer=0, iProduct=0,
            iSerialNumber=0, bNumConfigurations=1, address=3, bus=1, port_number=1, port_numbers=(1,), speed=3,
        )  # fmt: skip

    def get_configuration_descriptor(self, dev, config):
        return SimpleNamespace(
            bLength=9, bDescriptorType=2, wTotalLength=32, bNumInterfaces=1, bConfigurationValue=1,
            iConfiguration=0, bmAttributes=0x80, bMaxPower=50, extra_descriptors=[],
        )  # fmt: skip

    def get_interface_descriptor(self, dev, intf, alt, config):
        return SimpleNamespace(
            bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0, bNumEndpoints=2,
            bInterfaceClass=0xFF, bInterfaceSubClass=0, bInterfaceProtocol=0, iInterface=0, extra_descriptors=[],
        )  # fmt: skip

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        address = (EP_OUT, EP_IN)[ep]
        return SimpleNamespace(
            bLength=7, bDescriptorType=5, bEndpointAddress=address, bmAttributes=0x02, wMaxPacketSize=PACKET,
            bInterval=0, bRefresh=0, bSynchAddress=0, extra_descriptors=[],
        )  # fmt: skip

    def open_device(self, dev):
        return "handle"

    def close_device(self, handle):
        pass

    def set_configuration(self, handle, value):
        pass

    def get_configuration(self, handle):
        return 1

    def claim_interface(self, handle, intf):
        self.claimed.add(intf)

    def release_interface(self, handle, intf):
        self.claimed.discard(intf)

    def _check(self):
        if self.unplugged:
            raise usb.core.USBError("No such device", errno=errno.ENODEV)

    def bulk_write(self, handle, ep, intf, data, timeout):
        self._check()
        assert ep == EP_OUT and intf in self.claimed
        self.pending += self.engine.feed(bytes(data))
        if self.engine.disconnected:
            self.unplugged = True
        return len(data)

    def bulk_read(self, handle, ep, intf, buff, timeout):
        self._check()
        assert ep == EP_IN
        if not self.pending:
            raise usb.core.USBTimeoutError("Operation timed out", errno=errno.ETIMEDOUT)
        chunk, self.pending = self.pending[: len(buff)], self.pending[len(buff) :]
        buff[: len(chunk)] = array.array("B", chunk)
        return len(chunk)


@pytest.fixture
def fake():
    return FakeBackend(HVControllerEngine(N))


def controller(fake, **kw):
    transport = UsbTransport(VID, PID, backend=fake)
    return HVController(HVControllerConfig(transport="usb", timeout_s=0.05, **kw), transport=transport)


def test_usb_bulk_round_trip_in_packets(fake):
    with controller(fake) as hv:
        v = np.linspace(-100, 100, N)
        hv.write(v)  # 49 channels: the reply spans two 64-byte packets
        assert np.allclose(hv.read_back(), v, atol=0.01)
        assert fake.engine.frames_applied == 1
    assert fake.claimed == set()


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
    class Empty(FakeBackend):
        def enumerate_devices(self):
            return iter(())

    with pytest.raises(DeviceDisconnected, match="no USB device 0483:5740"):
        UsbTransport(VID, PID, backend=Empty(HVControllerEngine(N)))
