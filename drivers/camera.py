"""The camera interface shared by the Shack-Hartmann camera and the focal-spot camera.

A driver implements `_configure` (push settings to the device) and `_acquire` (one raw
frame); the base class validates settings, numbers frames, stamps them and applies the
region of interest in software where the device cannot.
"""

from __future__ import annotations

import time
from abc import abstractmethod
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from aoctl.core.errors import describe_validation_error

from .base import Device
from .errors import DeviceFault, OutOfRange

Trigger = Literal["software", "hardware"]


class Roi(BaseModel):
    """Region of interest in sensor pixels: first column x, first row y, width, height."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    x: int = Field(0, ge=0)
    y: int = Field(0, ge=0)
    width: int = Field(gt=0)
    height: int = Field(gt=0)


class CameraSettings(BaseModel):
    """Exposure (s), gain (device units, 1 = unity), ROI, trigger mode."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    exposure_s: float = Field(0.001, gt=0, le=60, description="exposure, s")
    gain: float = Field(1.0, gt=0, description="analogue gain, times the camera's base conversion gain")
    roi: Roi | None = Field(None, description="region of interest, sensor pixels (None: the whole sensor)")
    trigger: Trigger = Field("software", description="software (one exposure per grab), free_run or hardware")


@dataclass(frozen=True)
class RawFrame:
    """What a driver's `_acquire` may return instead of bare pixels: the pixels and what the device itself
    reports about them (None: not reported)."""

    pixels: np.ndarray
    exposure_s: float | None = None  # the exposure the device really used (rounded, clamped), s
    device_timestamp: float | None = None  # the device's own time stamp, s on its own clock
    device_frame_number: int | None = None  # the device's own frame counter (gaps: frames it dropped)
    exposure_started: float | None = None  # time.monotonic() when the exposure began, where the driver knows


@dataclass(frozen=True)
class Frame:
    """One image: pixels [row, col] in ADU, with when and how it was taken."""

    pixels: np.ndarray
    timestamp: float  # s since the epoch, when the frame was delivered
    frame_number: int
    exposure_s: float  # the device's reported exposure where it reports one, else the one set
    gain: float
    bit_depth: int
    delivered_monotonic: float = 0.0  # time.monotonic() at delivery: its exposure ended no later than this
    exposure_started: float = 0.0  # time.monotonic() of the exposure's start: the driver's, else delivery less it
    device_timestamp: float | None = None
    device_frame_number: int | None = None

    @property
    def saturation_level(self) -> int:
        return 2**self.bit_depth - 1

    def saturated_fraction(self) -> float:
        return float(np.mean(self.pixels >= self.saturation_level))


class Camera(Device):
    """A camera; grab() returns the next Frame or raises DeviceTimeout."""

    sensor_shape: tuple[int, int]  # (rows, cols)
    bit_depth: int
    hardware_roi: bool = False  # True: the device crops itself
    pixel_um: float | None = None  # the sensor's pixel pitch, um, where the driver knows it

    def __init__(self, settings: CameraSettings | None = None) -> None:
        super().__init__()
        self._settings = settings or CameraSettings()
        self._frame_number = 0

    @property
    def settings(self) -> CameraSettings:
        return self._settings

    @property
    def frame_shape(self) -> tuple[int, int]:
        """(rows, cols) of the frames grab() returns: the ROI's where one is set, else the sensor's."""
        roi = self._settings.roi
        return (roi.height, roi.width) if roi is not None else tuple(self.sensor_shape)

    def configure(self, **changes: Any) -> CameraSettings:
        """Change exposure_s, gain, roi (a dict or Roi) or trigger; OutOfRange if not valid here."""
        try:
            new = CameraSettings.model_validate({**self._settings.model_dump(), **changes})
        except ValidationError as e:
            raise OutOfRange(f"{type(self).__name__}: {describe_validation_error(e)}") from None
        if new.roi is not None:
            rows, cols = self.sensor_shape
            r = new.roi
            if r.x + r.width > cols or r.y + r.height > rows:
                raise OutOfRange(f"ROI {r.width}x{r.height}+{r.x}+{r.y} exceeds the {cols}x{rows} sensor")
        if self.is_open:
            try:
                self._configure(new)
            except BaseException:  # refused part-way (an ROI's size set, its offset not): back to the old
                try:
                    self._configure(self._settings)
                except Exception:  # noqa: BLE001 - the first refusal is the one to tell
                    pass
                raise
        self._settings = new
        return new

    def _do_open(self) -> None:
        self._open_device()
        try:
            self._configure(self._settings)
        except BaseException:  # settings the device refuses: closed again, its claim let go
            self._do_close()
            raise

    @abstractmethod
    def _open_device(self) -> None: ...

    @abstractmethod
    def _configure(self, settings: CameraSettings) -> None:
        """Push settings to the device (exposure, gain, trigger, and ROI if hardware_roi)."""

    @abstractmethod
    def _acquire(self, timeout_s: float) -> np.ndarray | RawFrame:
        """The next raw frame (pixels, or a RawFrame with what the device reports); DeviceTimeout if none
        arrives within timeout_s."""

    def trigger(self) -> None:
        """Software trigger: start one exposure (cameras in free run or hardware trigger ignore it)."""

    def grab(self, timeout_s: float = 2.0) -> Frame:
        self._check_open()
        if self._settings.trigger == "software":
            self.trigger()
        raw = self._acquire(timeout_s)
        delivered = time.monotonic()
        if not isinstance(raw, RawFrame):
            raw = RawFrame(raw)
        pixels = raw.pixels
        roi = self._settings.roi
        if roi is not None and not self.hardware_roi:
            pixels = pixels[roi.y : roi.y + roi.height, roi.x : roi.x + roi.width]
        self._frame_number += 1
        s = self._settings
        exposure = s.exposure_s if raw.exposure_s is None else float(raw.exposure_s)
        return Frame(
            np.ascontiguousarray(pixels),
            time.time(),
            self._frame_number,
            exposure,
            s.gain,
            self.bit_depth,
            delivered,
            delivered - exposure if raw.exposure_started is None else float(raw.exposure_started),
            raw.device_timestamp,
            raw.device_frame_number,
        )

    def status(self) -> dict[str, Any]:
        return {
            "open": self.is_open,
            "sensor": list(self.sensor_shape),
            "bit_depth": self.bit_depth,
            "frames": self._frame_number,
            **self._settings.model_dump(),
        }


# GenICam (PFNC) mono pixel formats the machine-vision drivers read, and their bits per pixel
MONO_BITS = {"Mono8": 8, "Mono10": 10, "Mono10p": 10, "Mono12": 12, "Mono12p": 12, "Mono12Packed": 12, "Mono16": 16}


def mono_format(have: list[str], wanted: str | None, who: str) -> str:
    """The pixel format to set: `wanted` if the camera `who` has it, else (None) its deepest mono one;
    OutOfRange or DeviceFault saying what it has."""
    if wanted is None:
        deepest = max((f for f in have if f in MONO_BITS), key=lambda f: MONO_BITS[f], default=None)
        if deepest is None:
            raise DeviceFault(f"{who} has no mono pixel format (it has {', '.join(have)})")
        return deepest
    if wanted not in have:
        raise OutOfRange(f"{who} has no pixel format {wanted}: {', '.join(f for f in have if f in MONO_BITS)}")
    return wanted
