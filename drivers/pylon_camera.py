"""Basler cameras through pylon (pypylon): `driver = "pylon"` for either camera.

Needs the optional extra `pip install 'aoctl[pylon]'`.  The camera is opened by serial
number or user-defined name and claimed by its serial number (drivers/ownership.py), so two
processes never drive one camera while two benches on one PC do not block each other.  The
GenICam standard features are read from the camera, limits and increments included, never
assumed: ExposureTime (us), Gain (dB; the settings' gain is linear, 1 = the camera's 0 dB),
PixelFormat (Mono8/10/12/16 and the packed Mono10p/12p/12Packed where the camera has them,
unpacked by pylon), Width/Height/OffsetX/OffsetY (a request off the camera's increments is
refused with the increment), TriggerMode/TriggerSource (Software, or a hardware line).
Every frame carries the camera's time stamp and block id; a gap in the block ids counts as
dropped frames, a failed grab as an incomplete one (never passed on).  Tested against
pylon's camera emulation (`PYLON_CAMEMU=N`).  A hardware trigger line is tested only at the
SDK boundary: the emulation has none.  `play` shows given pixels on an emulated camera (pylon's
image-file playback), for the simulated bench's frames to travel through the real stack (sim/playback.py).
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import tempfile
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .camera import MONO_BITS, CameraSettings, RawFrame, mono_format
from .errors import DeviceDisconnected, DeviceError, DeviceFault, DeviceTimeout, OutOfRange
from .machine_vision import MachineVisionCamera
from .ownership import DeviceClaim

log = logging.getLogger("aoctl.drivers.pylon")


class PylonCameraOptions(BaseModel):
    """[*_camera] options of `driver = "pylon"`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    serial_number: str | None = Field(None, description="the camera's serial number (None: the only camera)")
    user_name: str | None = Field(None, description="or its user-defined name (DeviceUserID)")
    pixel_format: Literal["Mono8", "Mono10", "Mono10p", "Mono12", "Mono12p", "Mono12Packed", "Mono16"] | None = Field(
        None, description="None: the camera's deepest mono format"
    )
    trigger_line: str = Field("Line1", description="the input line of trigger = 'hardware'")
    black_level: float | None = Field(None, description="BlackLevel in the camera's units (None: as it is)")
    binning: int = Field(1, ge=1, le=16, description="BinningHorizontal and BinningVertical (1: none): the sensor "
                         "and its frames shrink by it")  # fmt: skip


def _pylon():
    try:
        from pypylon import genicam, pylon
    except ImportError:
        raise DeviceError("Basler cameras need pypylon: pip install 'aoctl[pylon]'") from None
    return pylon, genicam


def list_cameras() -> list[dict[str, str]]:
    """Every camera pylon sees (vendor, model, serial, user name, class)."""
    pylon, _ = _pylon()
    return [
        {"stack": "pylon", "vendor": d.GetVendorName(), "model": d.GetModelName(), "serial": d.GetSerialNumber(),
         "user_id": d.GetUserDefinedName(), "interface": d.GetDeviceClass()}
        for d in pylon.TlFactory.GetInstance().EnumerateDevices()
    ]  # fmt: skip


class PylonCamera(MachineVisionCamera):
    """A Basler camera; frames are cropped by the camera itself (hardware ROI)."""

    stack = "pylon"

    def __init__(self, options: PylonCameraOptions, settings: CameraSettings | None = None) -> None:
        super().__init__(options, settings)
        self._cam = None
        self._tick_s = 1e-9  # the time stamp's tick (ns on USB3 and the emulation)
        self._exposure_s: float | None = None  # as the camera applied it
        self._playback_dir: str | None = None  # where `play` writes the image the emulation shows

    # --- open / close ------------------------------------------------------------------
    def _find(self, pylon):
        o = self.options
        devices = list(pylon.TlFactory.GetInstance().EnumerateDevices())
        if o.serial_number is not None:
            devices = [d for d in devices if d.GetSerialNumber() == o.serial_number]
        if o.user_name is not None:
            devices = [d for d in devices if d.GetUserDefinedName() == o.user_name]
        wanted = o.serial_number or o.user_name
        if not devices:
            raise DeviceDisconnected(f"no Basler camera {wanted or ''} found by pylon".replace("  ", " "))
        if len(devices) > 1 and wanted is None:
            serials = ", ".join(d.GetSerialNumber() for d in devices)
            raise DeviceFault(f"pylon sees {len(devices)} cameras ({serials}): give serial_number or user_name")
        return devices[0]

    def _open_device(self) -> None:
        pylon, genicam = _pylon()
        info = self._find(pylon)
        self.serial = info.GetSerialNumber()
        if self._claim is None:  # opened again after it was gone: the claim was kept
            self._claim = DeviceClaim.by_name(f"camera-pylon-{self.serial}", f"Basler camera {self.serial}")
        try:
            self._cam = pylon.InstantCamera(pylon.TlFactory.GetInstance().CreateDevice(info))
            self._cam.Open()
            self._select_format()
            b = self.options.binning
            if b != 1:
                self._set_int("BinningHorizontal", b, "binning")
                self._set_int("BinningVertical", b, "binning")
            self.sensor_shape = (int(self._node("SensorHeight", "HeightMax").GetValue()) // b,
                                 int(self._node("SensorWidth", "WidthMax").GetValue()) // b)  # fmt: skip
            if self.options.black_level is not None:
                self._set_float("BlackLevel", self.options.black_level, "black level")
        except genicam.GenericException as e:
            self._do_close()
            raise DeviceFault(f"Basler camera {self.serial}: {str(e).splitlines()[0]}") from None
        except BaseException:
            self._do_close()
            raise

    def _drop_device(self) -> None:
        cam, self._cam = self._cam, None
        if cam is not None:
            try:
                if cam.IsGrabbing():
                    cam.StopGrabbing()
                cam.Close()
                cam.DestroyDevice()
            except Exception as e:  # noqa: BLE001 - a camera gone mid-close must still release its claim
                log.warning("Basler camera %s: close: %s", self.serial, str(e).splitlines()[0])

    def _do_close(self) -> None:
        self._drop_device()
        self._release_claim()
        if self._playback_dir is not None:
            shutil.rmtree(self._playback_dir, ignore_errors=True)
            self._playback_dir = None

    # --- features ----------------------------------------------------------------------
    def _node(self, *names: str):
        _, genicam = _pylon()
        nodes = self._cam.GetNodeMap()
        for name in names:
            node = nodes.GetNode(name)
            if node is not None and genicam.IsAvailable(node):
                return node
        raise DeviceFault(f"Basler camera {self.serial} has no {' or '.join(names)}")

    def _select_format(self) -> None:
        node = self._node("PixelFormat")
        wanted = mono_format(list(node.Symbolics), self.options.pixel_format, f"Basler camera {self.serial}")
        node.SetValue(wanted)
        self.pixel_format, self.bit_depth = wanted, MONO_BITS[wanted]

    def _set_float(self, name: str, value: float, what: str) -> float:
        node = self._node(name)
        lo, hi = node.GetMin(), node.GetMax()
        if not lo <= value <= hi:
            raise OutOfRange(f"Basler camera {self.serial}: {what} {value:g} is outside its [{lo:g}, {hi:g}]")
        node.SetValue(float(value))
        return float(node.GetValue())

    def _set_int(self, name: str, value: int, what: str) -> None:
        node = self._node(name)
        lo, hi, inc = int(node.GetMin()), int(node.GetMax()), int(node.GetInc())
        if not lo <= value <= hi or (value - lo) % inc:
            raise OutOfRange(f"Basler camera {self.serial}: {what} {value} must lie in [{lo}, {hi}] in steps of {inc}")
        node.SetValue(int(value))

    def _configure(self, settings: CameraSettings) -> None:
        if self._cam is None:
            return
        grabbing = self._cam.IsGrabbing()
        if grabbing:  # geometry and trigger change only while the camera is not streaming
            self._cam.StopGrabbing()
        self._exposure_s = self._set_float("ExposureTime", settings.exposure_s * 1e6, "exposure (us)") * 1e-6
        self._set_float("Gain", 20 * math.log10(settings.gain), "gain (dB)")
        rows, cols = self.sensor_shape
        roi = settings.roi
        x, y, w, h = (0, 0, cols, rows) if roi is None else (roi.x, roi.y, roi.width, roi.height)
        self._node("OffsetX").SetValue(0)  # first make room: the offset bounds follow the size
        self._node("OffsetY").SetValue(0)
        self._set_int("Width", w, "ROI width")
        self._set_int("Height", h, "ROI height")
        self._set_int("OffsetX", x, "ROI x")
        self._set_int("OffsetY", y, "ROI y")
        self._node("TriggerSelector").SetValue("FrameStart")
        self._node("TriggerMode").SetValue("On")
        self._node("TriggerSource").SetValue(
            "Software" if settings.trigger == "software" else self.options.trigger_line
        )
        self._last_id = None

    # --- frames ------------------------------------------------------------------------
    def _start(self) -> None:
        pylon, _ = _pylon()
        if not self._cam.IsGrabbing():
            self._cam.StartGrabbing(pylon.GrabStrategy_OneByOne)

    def trigger(self) -> None:
        self._ensure_open()
        self._start()
        try:
            if self._cam.WaitForFrameTriggerReady(1000, 0):  # 0: return on timeout
                self._cam.ExecuteSoftwareTrigger()
        except Exception as e:  # noqa: BLE001
            raise self._lost(e) from None

    def play(self, pixels: np.ndarray) -> None:
        """Emulated cameras only: the frames grabbed next show `pixels` (the frame's shape, ADU of the pixel
        format), through pylon's image-file playback (ImageFilename); DeviceFault on a real camera."""
        import cv2

        self._check_open()
        node = self._cam.GetNodeMap().GetNode("ImageFilename")
        _, genicam = _pylon()
        if node is None or not genicam.IsAvailable(node):
            raise DeviceFault(f"Basler camera {self.serial} is not an emulated camera: it has no image playback")
        pixels = np.asarray(pixels)
        top = 2**self.bit_depth - 1
        if pixels.shape != self.frame_shape or pixels.min() < 0 or pixels.max() > top:
            raise OutOfRange(f"Basler camera {self.serial}: playback needs a {self.frame_shape} frame in "
                             f"[0, {top}] ADU, not {pixels.shape} in [{pixels.min()}, {pixels.max()}]")  # fmt: skip
        if self._playback_dir is None:
            self._playback_dir = tempfile.mkdtemp(prefix=f"aoctl-pylon-{self.serial}-")
        path = os.path.join(self._playback_dir, "frame.png")
        # the emulation maps the 16-bit file's full scale onto the pixel format's
        image = np.round(pixels).astype(np.uint16) << (16 - self.bit_depth)
        if not cv2.imwrite(path + ".new.png", image):
            raise DeviceFault(f"Basler camera {self.serial}: could not write the playback image {path}")
        os.replace(path + ".new.png", path)
        if self._cam.IsGrabbing():  # the file is read when set, and only while the camera is not streaming
            self._cam.StopGrabbing()
        self._node("TestImageSelector").SetValue("Off")
        self._node("ImageFileMode").SetValue("On")
        node.SetValue(path)
        self._last_id = None  # a new stream numbers its blocks from 0

    def _lost(self, e: Exception) -> DeviceError:
        if self._cam is not None and self._cam.IsCameraDeviceRemoved():
            self._gone.set()
            return DeviceDisconnected(f"Basler camera {self.serial} is gone ({str(e).splitlines()[0]}); "
                                      "the next grab opens it again")  # fmt: skip
        return DeviceFault(f"Basler camera {self.serial}: {str(e).splitlines()[0]}")

    def _acquire(self, timeout_s: float) -> RawFrame:
        pylon, _ = _pylon()
        self._ensure_open()
        self._start()
        try:
            result = self._cam.RetrieveResult(max(1, int(timeout_s * 1000)), pylon.TimeoutHandling_Return)
        except Exception as e:  # noqa: BLE001 - pylon raises on a removed device, among others
            raise self._lost(e) from None
        if result is None or not result.IsValid():
            if self._cam.IsCameraDeviceRemoved():
                self._gone.set()
                raise DeviceDisconnected(f"Basler camera {self.serial} is gone; the next grab opens it again")
            raise DeviceTimeout(f"Basler camera {self.serial}: no frame within {timeout_s:g} s")
        try:
            if not result.GrabSucceeded():
                self.incomplete += 1
                raise DeviceFault(f"Basler camera {self.serial}: incomplete frame ({result.GetErrorDescription()})")
            block = int(result.BlockID)
            self._count_frame_id(block)
            pixels = np.array(result.GetArray(), copy=True)
            # the exposure the camera applied at the last configure (read back then, not once per frame)
            return RawFrame(pixels, self._exposure_s, float(result.TimeStamp) * self._tick_s, block)
        finally:
            result.Release()
