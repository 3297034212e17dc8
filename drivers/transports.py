"""Byte links for the HV controller: a serial line (pyserial) and raw USB bulk endpoints (pyusb)."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import termios

from .errors import DeviceDisconnected, DeviceError
from .ownership import DeviceBusy, DeviceClaim

_TermiosError = termios.error  # pyserial's POSIX backend lets these through (a pty whose other side closed)


class SerialTransport:
    """A serial port or pyserial URL (/dev/ttyUSB0, /dev/ttyACM0 for USB-CDC, a pty, rfc2217://), held by
    this process alone (drivers/ownership.py): claimed before it is opened, then opened exclusively."""

    def __init__(self, port: str, baudrate: int = 115200) -> None:
        import serial

        self._serial_mod = serial
        what = f"serial port {port}"
        if "://" in port:
            self.claim = DeviceClaim.by_name(port, what)
        elif os.path.exists(port):
            self.claim = DeviceClaim.on_node(port, what)
        else:
            raise DeviceDisconnected(f"cannot open {what}: no such device")
        try:
            self.port = serial.serial_for_url(port, baudrate=baudrate, timeout=0.1, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as e:
            self.claim.release()
            if getattr(e, "errno", None) == errno.EBUSY:
                raise DeviceBusy(f"{what} is open exclusively in another process") from None
            raise DeviceDisconnected(f"cannot open {what}: {e}") from None
        self._exclusive = self._ioctl(termios.TIOCEXCL)  # from now on only root can open it beside us
        self.name = port

    def _ioctl(self, request: int) -> bool:
        fd = getattr(self.port, "fd", None)
        if not isinstance(fd, int) or fd < 0:
            return False
        try:
            fcntl.ioctl(fd, request)
        except OSError:
            return False
        return True

    def write(self, data: bytes) -> None:
        try:
            self.port.write(data)
            self.port.flush()
        except (self._serial_mod.SerialException, OSError, _TermiosError) as e:
            raise DeviceDisconnected(f"serial port {self.name}: write failed ({e})") from None

    def read_some(self, timeout_s: float) -> bytes:
        try:
            self.port.timeout = max(timeout_s, 0.0)
            first = bytes(self.port.read(1))
            waiting = self.port.in_waiting if first else 0
            return first + (bytes(self.port.read(waiting)) if waiting else b"")
        except (self._serial_mod.SerialException, OSError, _TermiosError) as e:
            raise DeviceDisconnected(f"serial port {self.name}: read failed ({e})") from None

    def discard_input(self) -> None:
        try:
            self.port.reset_input_buffer()
        except (self._serial_mod.SerialException, OSError, _TermiosError) as e:
            raise DeviceDisconnected(f"serial port {self.name}: {e}") from None

    def close(self) -> None:
        if self._exclusive:
            self._ioctl(termios.TIOCNXCL)
        try:
            self.port.close()
        except (self._serial_mod.SerialException, OSError, _TermiosError):
            pass
        self.claim.release()


class UsbTransport:
    """Raw bulk OUT/IN endpoints of a USB device found by vendor and product id."""

    def __init__(
        self,
        vendor_id: int,
        product_id: int,
        interface: int = 0,
        endpoint_out: int | None = None,
        endpoint_in: int | None = None,
        serial_number: str | None = None,
        backend=None,
    ) -> None:
        import usb.core
        import usb.util

        self._usb = usb
        kwargs = {"idVendor": vendor_id, "idProduct": product_id, "backend": backend}
        if serial_number is not None:
            kwargs["serial_number"] = serial_number
        try:
            dev = usb.core.find(**kwargs)
        except usb.core.NoBackendError:
            raise DeviceError("no USB backend (install libusb-1.0) for the HV controller") from None
        if dev is None:
            raise DeviceDisconnected(f"no USB device {vendor_id:04x}:{product_id:04x} found")
        self.claim = usb_claim(dev, f"USB device {vendor_id:04x}:{product_id:04x}")
        try:
            dev.set_configuration()
            intf = dev.get_active_configuration()[(interface, 0)]
            usb.util.claim_interface(dev, interface)
        except usb.core.USBError as e:
            self.claim.release()
            if getattr(e, "errno", None) == errno.EBUSY:
                raise DeviceBusy(f"USB device {vendor_id:04x}:{product_id:04x}: its interface {interface} is "
                                 "claimed by another process") from None  # fmt: skip
            raise DeviceDisconnected(f"USB device {vendor_id:04x}:{product_id:04x}: {e}") from None

        def endpoint(address: int | None, direction: int):
            def match(ep) -> bool:
                if address is not None:
                    return ep.bEndpointAddress == address
                return (
                    usb.util.endpoint_direction(ep.bEndpointAddress) == direction
                    and usb.util.endpoint_type(ep.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK
                )

            ep = usb.util.find_descriptor(intf, custom_match=match)
            if ep is None:
                raise DeviceError(f"USB device {vendor_id:04x}:{product_id:04x} has no such bulk endpoint")
            return ep

        self.dev, self.interface = dev, interface
        self.ep_out = endpoint(endpoint_out, usb.util.ENDPOINT_OUT)
        self.ep_in = endpoint(endpoint_in, usb.util.ENDPOINT_IN)
        self.name = f"usb {vendor_id:04x}:{product_id:04x}"
        self._buffer = b""

    def _failed(self, e) -> DeviceError:
        if getattr(e, "errno", None) in (errno.ENODEV, errno.EPIPE, errno.EIO):
            return DeviceDisconnected(f"{self.name}: device gone ({e})")
        return DeviceError(f"{self.name}: {e}")

    def write(self, data: bytes) -> None:
        try:
            written = self.ep_out.write(data, timeout=1000)
        except self._usb.core.USBError as e:
            raise self._failed(e) from None
        if written != len(data):
            raise DeviceError(f"{self.name}: wrote {written} of {len(data)} bytes")

    def read_some(self, timeout_s: float) -> bytes:
        """The bytes buffered, or else one bulk IN packet within timeout_s (replies may span packets)."""
        if not self._buffer:
            timeout_ms = max(int(timeout_s * 1000), 1)
            try:
                self._buffer = bytes(self.ep_in.read(self.ep_in.wMaxPacketSize, timeout=timeout_ms))
            except self._usb.core.USBTimeoutError:
                return b""
            except self._usb.core.USBError as e:
                raise self._failed(e) from None
        out, self._buffer = self._buffer, b""
        return out

    def discard_input(self) -> None:
        """Drop buffered bytes and whatever the device still has queued (a late reply)."""
        self._buffer = b""
        for _ in range(16):
            try:
                if not self.ep_in.read(self.ep_in.wMaxPacketSize, timeout=1):
                    return
            except self._usb.core.USBTimeoutError:
                return
            except self._usb.core.USBError as e:
                raise self._failed(e) from None

    def close(self) -> None:
        try:
            self._usb.util.release_interface(self.dev, self.interface)
            self._usb.util.dispose_resources(self.dev)
        except self._usb.core.USBError:
            pass
        finally:
            self.claim.release()


def usb_claim(dev, what: str) -> DeviceClaim:
    """Claim a USB device on its node /dev/bus/usb/BBB/DDD where it has one, else by its ids and place."""
    bus, address = getattr(dev, "bus", None), getattr(dev, "address", None)
    node = f"/dev/bus/usb/{bus:03d}/{address:03d}" if bus is not None and address is not None else None
    if node and os.path.exists(node):
        return DeviceClaim.on_node(node, what)
    serial = None
    with contextlib.suppress(Exception):  # reading the serial string needs access the claim does not
        serial = dev.serial_number
    key = f"usb-{dev.idVendor:04x}-{dev.idProduct:04x}-" + (serial or f"bus{bus}-address{address}")
    return DeviceClaim.by_name(key, what)
