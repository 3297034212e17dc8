"""GigE Vision and USB3 Vision cameras through Aravis: `driver = "aravis"` for either camera.

Needs the optional extra `pip install 'aoctl[aravis]'` (aravis-python bundles libaravis and its
typelib; PyGObject builds against the system's gobject-introspection: on Debian
`apt install libgirepository1.0-dev libcairo2-dev pkg-config`).  The camera is opened by serial
number, by user-defined name (DeviceUserID) or by Aravis's device id or address, and claimed by
its serial number (drivers/ownership.py).  Its own limits and increments are read, never assumed:
ExposureTime (us), Gain (the settings' gain is linear, 1 = the camera's 0 dB), PixelFormat
(Mono8/10/12/16 and the packed Mono10p, Mono12p and Mono12Packed, unpacked here), binning, the ROI
(Width/Height/OffsetX/OffsetY; a request off the increments is refused with them), TriggerSource
(Software, or a hardware line).  Every frame carries the camera's time stamp and frame id; a gap
in the ids counts as dropped frames, a buffer that did not complete as an incomplete one (never
passed on).  A camera that drops off the network is a DeviceDisconnected; the next grab opens
it again once it answers.  Tested against Aravis's fake GigE Vision camera
(`arv-fake-gv-camera-0.8`, real GVCP and GVSP on loopback).
"""

from __future__ import annotations

import logging
import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .camera import MONO_BITS, CameraSettings, RawFrame, mono_format
from .errors import DeviceDisconnected, DeviceError, DeviceFault, DeviceTimeout, OutOfRange
from .machine_vision import MachineVisionCamera
from .ownership import DeviceClaim

log = logging.getLogger("aoctl.drivers.aravis")

INSTALL = "pip install 'aoctl[aravis]' (on Debian first: apt install libgirepository1.0-dev libcairo2-dev pkg-config)"


class AravisCameraOptions(BaseModel):
    """[*_camera] options of `driver = "aravis"`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    serial_number: str | None = Field(None, description="the camera's serial number (None: the only camera)")
    user_name: str | None = Field(None, description="or its user-defined name (DeviceUserID)")
    device_id: str | None = Field(None, description="or Aravis's id or the camera's address (arv-tool-0.8)")
    pixel_format: Literal["Mono8", "Mono10", "Mono10p", "Mono12", "Mono12p", "Mono12Packed", "Mono16"] | None = Field(
        None, description="None: the camera's deepest mono format"
    )
    trigger_line: str = Field("Line0", description="the input line of trigger = 'hardware'")
    black_level: float | None = Field(None, description="BlackLevel in the camera's units (None: as it is)")
    binning: int = Field(1, ge=1, le=16, description="BinningHorizontal and BinningVertical (1: none): the sensor "
                         "and its frames shrink by it")  # fmt: skip
    buffers: int = Field(8, ge=2, le=256, description="frames the stream may hold before one is dropped")


def _aravis():
    try:
        import aravis
    except (ImportError, ValueError):  # ValueError: PyGObject present, the typelib not
        raise DeviceError(f"GigE Vision / USB3 Vision cameras need Aravis: {INSTALL}") from None
    return aravis.Aravis


def list_cameras() -> list[dict[str, str]]:
    """Every camera Aravis sees (vendor, model, serial, id, protocol and address)."""
    ar = _aravis()
    ar.update_device_list()
    return [
        {"stack": "aravis", "vendor": ar.get_device_vendor(i) or "", "model": ar.get_device_model(i) or "",
         "serial": ar.get_device_serial_nbr(i) or "", "user_id": ar.get_device_id(i) or "",
         "interface": f"{ar.get_device_protocol(i)} {ar.get_device_address(i)}"}
        for i in range(ar.get_n_devices())
    ]  # fmt: skip


def unpack(data: bytes | np.ndarray, pixel_format: str, shape: tuple[int, int]) -> np.ndarray:
    """Pixels (rows, cols) of one frame's payload in `pixel_format` (GenICam PFNC names): 8-bit formats as
    uint8, the rest as uint16 holding the camera's 10, 12 or 16 bits.

    Mono10/Mono12/Mono16: one little-endian 16-bit word per pixel.  Mono12p: PFNC's LSB-first bit stream,
    2 pixels in 3 bytes (p0 = b0 | (b1 & 0xF) << 8, p1 = b1 >> 4 | b2 << 4).  Mono12Packed (GigE Vision's
    own): p0 = b0 << 4 | (b1 & 0xF), p1 = b2 << 4 | b1 >> 4.  Mono10p: 4 pixels in 5 bytes, LSB first."""
    raw = np.frombuffer(data, np.uint8)
    n = shape[0] * shape[1]
    needed = {"Mono8": n, "Mono10": 2 * n, "Mono12": 2 * n, "Mono16": 2 * n, "Mono12p": 3 * ((n + 1) // 2),
              "Mono12Packed": 3 * ((n + 1) // 2), "Mono10p": 5 * ((n + 3) // 4)}.get(pixel_format)  # fmt: skip
    if needed is None:
        raise DeviceFault(f"pixel format {pixel_format} is not a mono format aoctl reads")
    if raw.size < needed:
        raise DeviceFault(f"a {pixel_format} frame of {raw.size} bytes is short of {shape[1]} x {shape[0]} pixels")
    if pixel_format == "Mono8":
        out = raw[:n]
    elif pixel_format in ("Mono10", "Mono12", "Mono16"):
        out = raw[: 2 * n].view("<u2")
    elif pixel_format in ("Mono12p", "Mono12Packed"):
        b = raw[: 3 * ((n + 1) // 2)].reshape(-1, 3).astype(np.uint16)
        if pixel_format == "Mono12p":
            first, second = b[:, 0] | (b[:, 1] & 0xF) << 8, b[:, 1] >> 4 | b[:, 2] << 4
        else:
            first, second = b[:, 0] << 4 | (b[:, 1] & 0xF), b[:, 2] << 4 | b[:, 1] >> 4
        out = np.stack([first, second], axis=1).reshape(-1)[:n]
    else:  # Mono10p
        b = raw[: 5 * ((n + 3) // 4)].reshape(-1, 5).astype(np.uint64)
        word = b[:, 0] | b[:, 1] << 8 | b[:, 2] << 16 | b[:, 3] << 24 | b[:, 4] << 32
        out = np.stack([(word >> (10 * k)) & 0x3FF for k in range(4)], axis=1).reshape(-1)[:n].astype(np.uint16)
    return np.array(out.reshape(shape), copy=True)


class AravisCamera(MachineVisionCamera):
    """A GigE Vision or USB3 Vision camera; frames are cropped by the camera itself (hardware ROI)."""

    stack = "aravis"

    def __init__(self, options: AravisCameraOptions, settings: CameraSettings | None = None) -> None:
        super().__init__(options, settings)
        self._cam = None
        self._stream = None
        self._exposure_s: float | None = None
        # the base's `_gone` is also set from Aravis's "control-lost" signal, on its own thread

    # --- open / close ------------------------------------------------------------------
    def _find(self, ar) -> tuple[str, str]:
        """Aravis's id and the serial number of the camera the options name; DeviceDisconnected if none,
        DeviceFault if ambiguous."""
        o = self.options
        ar.update_device_list()
        found = [(ar.get_device_id(i), ar.get_device_serial_nbr(i), ar.get_device_address(i))
                 for i in range(ar.get_n_devices())]  # fmt: skip
        if o.serial_number is not None:
            found = [f for f in found if f[1] == o.serial_number]
        if o.device_id is not None:
            found = [f for f in found if o.device_id in (f[0], f[2])]
        if o.user_name is not None:
            found = [f for f in found if self._user_id(ar, f[0]) == o.user_name]
        wanted = o.serial_number or o.device_id or o.user_name
        if not found:
            raise DeviceDisconnected(f"no camera {wanted or ''} found by Aravis".replace("  ", " "))
        if len(found) > 1 and wanted is None:
            serials = ", ".join(f[1] for f in found)
            raise DeviceFault(f"Aravis sees {len(found)} cameras ({serials}): give serial_number or user_name")
        return found[0][0], found[0][1] or found[0][0]

    @staticmethod
    def _user_id(ar, device_id: str) -> str | None:
        try:
            device = ar.Camera.new(device_id).get_device()
            return device.get_string_feature_value("DeviceUserID")
        except Exception:  # noqa: BLE001 - a camera without the feature has no user name
            return None

    def _open_device(self) -> None:
        ar = _aravis()
        device_id, self.serial = self._find(ar)
        if self._claim is None:  # before the camera is asked for control: another host's hold is said at once
            self._claim = DeviceClaim.by_name(f"camera-aravis-{self.serial}", f"camera {self.serial}")
        try:
            cam = ar.Camera.new(device_id)
        except Exception as e:  # noqa: BLE001 - GLib errors
            self._do_close()
            raise DeviceFault(f"camera {self.serial}: {_line(e)}") from None
        self._cam = cam
        try:
            cam.get_device().connect("control-lost", lambda *_: self._gone.set())
            self._select_format()
            b = self.options.binning
            if b != 1:
                if not cam.is_binning_available():
                    raise OutOfRange(f"camera {self.serial} has no binning")
                self._check_int(b, cam.get_x_binning_bounds(), 1, "binning")
                self._check_int(b, cam.get_y_binning_bounds(), 1, "binning")
                cam.set_binning(b, b)
            width, height = cam.get_sensor_size()
            self.sensor_shape = (int(height) // b, int(width) // b)
            if self.options.black_level is not None and cam.is_feature_available("BlackLevel"):
                self._set_float("BlackLevel", self.options.black_level, "black level")
        except BaseException:
            self._do_close()
            raise

    def _do_close(self) -> None:
        self._stop()
        self._cam = None
        self._release_claim()

    def _stop(self) -> None:
        cam, self._stream = self._cam, None
        if cam is not None and not self._gone.is_set():
            try:
                cam.stop_acquisition()
            except Exception as e:  # noqa: BLE001 - a camera gone mid-stop must still be let go
                log.debug("camera %s: stop: %s", self.serial, _line(e))

    # --- features ----------------------------------------------------------------------
    def _select_format(self) -> None:
        have = list(self._cam.dup_available_pixel_formats_as_strings())
        wanted = mono_format(have, self.options.pixel_format, f"camera {self.serial}")
        self._cam.set_pixel_format_from_string(wanted)
        self.pixel_format, self.bit_depth = wanted, MONO_BITS[wanted]

    def _set_float(self, name: str, value: float, what: str) -> float:
        lo, hi = self._cam.get_float_bounds(name)
        if not lo <= value <= hi:
            raise OutOfRange(f"camera {self.serial}: {what} {value:g} is outside its [{lo:g}, {hi:g}]")
        self._cam.set_float(name, float(value))
        return float(self._cam.get_float(name))

    def _check_int(self, value: int, bounds, increment: int, what: str) -> None:
        lo, hi = int(bounds[0]), int(bounds[1])
        if not lo <= value <= hi or (value - lo) % max(int(increment), 1):
            raise OutOfRange(f"camera {self.serial}: {what} {value} must lie in [{lo}, {hi}] in steps of {increment}")

    def _configure(self, settings: CameraSettings) -> None:
        if self._cam is None:
            return
        cam = self._cam
        self._stop()  # geometry, format and trigger change only while the camera is not streaming
        try:
            lo, hi = cam.get_exposure_time_bounds()  # ExposureTime, or the older ExposureTimeAbs: Aravis knows which
            us = settings.exposure_s * 1e6
            if not lo <= us <= hi:
                raise OutOfRange(f"camera {self.serial}: exposure (us) {us:g} is outside its [{lo:g}, {hi:g}]")
            cam.set_exposure_time(us)
            self._exposure_s = float(cam.get_exposure_time()) * 1e-6
            lo, hi = cam.get_gain_bounds()
            db = 20 * math.log10(settings.gain)
            if not lo <= db <= hi:
                raise OutOfRange(f"camera {self.serial}: gain (dB) {db:g} is outside its [{lo:g}, {hi:g}]")
            cam.set_gain(db)
            rows, cols = self.sensor_shape
            roi = settings.roi
            x, y, w, h = (0, 0, cols, rows) if roi is None else (roi.x, roi.y, roi.width, roi.height)
            self._check_int(w, cam.get_width_bounds(), cam.get_width_increment(), "ROI width")
            self._check_int(h, cam.get_height_bounds(), cam.get_height_increment(), "ROI height")
            cam.set_region(0, 0, w, h)  # the offsets' bounds follow the size
            self._check_int(x, cam.get_x_offset_bounds(), cam.get_x_offset_increment(), "ROI x")
            self._check_int(y, cam.get_y_offset_bounds(), cam.get_y_offset_increment(), "ROI y")
            cam.set_region(x, y, w, h)
            sources = list(cam.dup_available_trigger_sources())
            source = "Software" if settings.trigger == "software" else self.options.trigger_line
            if source not in sources:
                raise OutOfRange(f"camera {self.serial} has no trigger source {source}: {', '.join(sources)}")
            cam.set_trigger(source)
        except DeviceError:
            raise
        except Exception as e:  # noqa: BLE001 - GLib errors from the camera
            raise self._failure(e) from None
        self._last_id = None

    # --- frames ------------------------------------------------------------------------
    def _start(self) -> None:
        if self._stream is not None:
            return
        ar = _aravis()
        cam = self._cam
        stream = cam.create_stream(None, None)
        payload = cam.get_payload()
        for _ in range(self.options.buffers):
            stream.push_buffer(ar.Buffer.new_allocate(payload))
        cam.set_acquisition_mode(ar.AcquisitionMode.CONTINUOUS)
        cam.start_acquisition()
        self._stream = stream

    def _present(self) -> bool:
        """Whether the camera still answers discovery (GVCP broadcast, or the USB bus)."""
        ar = _aravis()
        ar.update_device_list()
        return any(ar.get_device_serial_nbr(i) == self.serial for i in range(ar.get_n_devices()))

    def _failure(self, e: Exception) -> DeviceError:
        # a control request that timed out: a camera off the network is told at once by discovery, where
        # Aravis's own heartbeat takes it about 25 s to say "control lost"
        if not self._gone.is_set() and "timeout" in _line(e).lower() and not self._present():
            self._gone.set()
        if self._gone.is_set():
            return DeviceDisconnected(f"camera {self.serial} is gone ({_line(e)}); the next grab opens it again")
        return DeviceFault(f"camera {self.serial}: {_line(e)}")

    def _drop_device(self) -> None:
        """A lost camera is let go without being told to stop: each request to it would time out."""
        self._stream = self._cam = None

    def trigger(self) -> None:
        self._ensure_open()
        try:
            self._start()
            self._cam.software_trigger()
        except Exception as e:  # noqa: BLE001
            raise self._failure(e) from None

    def _acquire(self, timeout_s: float) -> RawFrame:
        ar = _aravis()
        self._ensure_open()
        try:
            self._start()
            buffer = self._stream.timeout_pop_buffer(max(1, int(timeout_s * 1e6)))
        except Exception as e:  # noqa: BLE001
            raise self._failure(e) from None
        if buffer is None:
            if not self._gone.is_set() and not self._present():
                self._gone.set()
            if self._gone.is_set():
                raise DeviceDisconnected(f"camera {self.serial} is gone; the next grab opens it again")
            raise DeviceTimeout(f"camera {self.serial}: no frame within {timeout_s:g} s")
        try:
            frame_id = int(buffer.get_frame_id())  # an incomplete frame has its id too: it is not also a dropped one
            self._count_frame_id(frame_id)
            if buffer.get_status() != ar.BufferStatus.SUCCESS:
                self.incomplete += 1
                raise DeviceFault(f"camera {self.serial}: incomplete frame ({buffer.get_status().value_nick})")
            shape = (int(buffer.get_image_height()), int(buffer.get_image_width()))
            pixels = unpack(buffer.get_data(), self.pixel_format, shape)
            return RawFrame(pixels, self._exposure_s, float(buffer.get_timestamp()) * 1e-9, frame_id)
        finally:
            self._stream.push_buffer(buffer)


def _line(e: Exception) -> str:
    text = getattr(e, "message", None) or str(e) or type(e).__name__
    return text.splitlines()[0]
