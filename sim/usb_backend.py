"""The HV controller on USB without hardware: fake pyusb backends for the real `UsbTransport` code.

`EngineBackend` feeds the bulk endpoints straight into an `HVControllerEngine` in this process
(the unit tests); `PtyBackend` carries them over a pseudo-terminal to an `EmulatedHVController`
in another process (the safety campaign and signal trials: the host process speaks USB through
pyusb, the controller with its latency, misbehaviours and watchdog lives beside the witness).
Both give one device 0483:5740 with a bulk OUT and a bulk IN endpoint of 64-byte packets.
"""

from __future__ import annotations

import array
import errno
import os
import select
import termios
import tty
from types import SimpleNamespace

import usb.backend
import usb.core

from .hv_emulator import HVControllerEngine

VID, PID = 0x0483, 0x5740
EP_OUT, EP_IN, PACKET = 0x01, 0x81, 64


class _OneDevice(usb.backend.IBackend):
    """pyusb's view of one HV controller on USB: its descriptors, its interface claims, an unplug."""

    def __init__(self) -> None:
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

    def _check(self) -> None:
        if self.unplugged:
            raise usb.core.USBError("No such device", errno=errno.ENODEV)


class EngineBackend(_OneDevice):
    """The bulk endpoints feed an HVControllerEngine in this process."""

    def __init__(self, engine: HVControllerEngine) -> None:
        super().__init__()
        self.engine = engine
        self.pending = b""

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


class PtyBackend(_OneDevice):
    """The bulk endpoints carried over the pty `port` of an EmulatedHVController (in any process): OUT
    writes the bytes, IN reads at most a packet within the timeout; the pty hanging up is an unplug."""

    def __init__(self, port: str) -> None:
        super().__init__()
        self._fd = os.open(port, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self._fd)

    def _gone(self, e: OSError) -> usb.core.USBError:
        self.unplugged = True
        return usb.core.USBError(f"No such device ({e.strerror})", errno=errno.ENODEV)

    def bulk_write(self, handle, ep, intf, data, timeout):
        self._check()
        assert ep == EP_OUT and intf in self.claimed
        try:
            return os.write(self._fd, bytes(data))
        except OSError as e:
            raise self._gone(e) from None

    def bulk_read(self, handle, ep, intf, buff, timeout):
        self._check()
        assert ep == EP_IN
        try:
            readable, _, _ = select.select([self._fd], [], [], timeout / 1000)
            chunk = os.read(self._fd, len(buff)) if readable else b""
        except (OSError, termios.error) as e:
            raise self._gone(e if isinstance(e, OSError) else OSError(errno.EIO, str(e))) from None
        if readable and not chunk:
            raise self._gone(OSError(errno.EIO, "hung up"))
        if not chunk:
            raise usb.core.USBTimeoutError("Operation timed out", errno=errno.ETIMEDOUT)
        buff[: len(chunk)] = array.array("B", chunk)
        return len(chunk)

    def close(self) -> None:
        try:
            os.close(self._fd)
        except OSError:
            pass
