"""Typed device errors that callers can handle; each carries a one-line message."""

from __future__ import annotations

from aoctl.core.errors import AoctlError


class DeviceError(AoctlError):
    """Base of every error a device or driver raises."""


class DeviceTimeout(DeviceError):
    """The device did not answer (or deliver a frame) in time."""


class DeviceFault(DeviceError):
    """The device answered with an error (NAK, fault status, garbled or inconsistent reply)."""


class DeviceDisconnected(DeviceError):
    """The link to the device is gone (port closed, cable pulled, USB device removed)."""


class OutOfRange(DeviceError, ValueError):
    """A command outside the device's or the safety layer's limits; nothing was applied."""


class NotOpen(DeviceError):
    """The device is used before open() or after close()."""
