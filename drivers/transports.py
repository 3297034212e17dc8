"""Byte links for the HV controller: a serial line (pyserial) and raw USB bulk endpoints (pyusb)."""

from __future__ import annotations

import errno
import time

from .errors import DeviceDisconnected, DeviceError

try:  # pyserial's POSIX backend lets termios errors through (a pty whose other side closed)
    from termios import error as _TermiosError
except ImportError:  # pragma: no cover - not POSIX
    _TermiosError = OSError


class SerialTransport:
    """A serial port or pyserial URL (/dev/ttyUSB0, /dev/ttyACM0 for USB-CDC, a pty, loop://)."""

    def __init__(self, port: str, baudrate: int = 115200) -> None:
        import serial

        self._serial_mod = serial
        try:
            self.port = serial.serial_for_url(port, baudrate=baudrate, timeout=0.1, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as e:
            raise DeviceDisconnected(f"cannot open serial port {port}: {e}") from None
        self.name = port

    def write(self, data: bytes) -> None:
        try:
            self.port.write(data)
            self.port.flush()
        except (self._serial_mod.SerialException, OSError, _TermiosError) as e:
            raise DeviceDisconnected(f"serial port {self.name}: write failed ({e})") from None

    def read(self, n: int, timeout_s: float) -> bytes:
        try:
            self.port.timeout = max(timeout_s, 0.0)
            return bytes(self.port.read(n))
        except (self._serial_mod.SerialException, OSError, _TermiosError) as e:
            raise DeviceDisconnected(f"serial port {self.name}: read failed ({e})") from None

    def discard_input(self) -> None:
        try:
            self.port.reset_input_buffer()
        except (self._serial_mod.SerialException, OSError, _TermiosError) as e:
            raise DeviceDisconnected(f"serial port {self.name}: {e}") from None

    def close(self) -> None:
        try:
            self.port.close()
        except (self._serial_mod.SerialException, OSError, _TermiosError):
            pass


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
        try:
            dev.set_configuration()
            intf = dev.get_active_configuration()[(interface, 0)]
            usb.util.claim_interface(dev, interface)
        except usb.core.USBError as e:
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

    def read(self, n: int, timeout_s: float) -> bytes:
        deadline = time.monotonic() + timeout_s
        while len(self._buffer) < n:
            left_ms = int((deadline - time.monotonic()) * 1000)
            if left_ms <= 0:
                break
            try:
                packet = self.ep_in.read(self.ep_in.wMaxPacketSize, timeout=left_ms)
            except self._usb.core.USBTimeoutError:
                break
            except self._usb.core.USBError as e:
                raise self._failed(e) from None
            self._buffer += bytes(packet)
        out, self._buffer = self._buffer[:n], self._buffer[n:]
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
