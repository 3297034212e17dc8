"""GenICam cameras through harvesters and a GenTL producer: `driver = "genicam"` for either camera.

Needs the optional extra `pip install 'aoctl[genicam]'` and the GenTL producer (`.cti`) of the
camera's vendor or transport.  The camera is found by serial number or user-defined name among
those the producer lists, and claimed by its serial number (drivers/ownership.py).  Its features
are read from its node map, limits and increments included, never assumed: ExposureTime (us;
or the name `exposure_node` gives), Gain (dB; the settings' gain is linear), PixelFormat (the
deepest mono format unless `pixel_format` says another; packed formats unpacked as the Aravis
driver does), Width/Height/OffsetX/OffsetY, BinningHorizontal/Vertical, BlackLevel,
TriggerMode/TriggerSource/TriggerSoftware.  A feature the settings need and the camera lacks is
refused with its name; `exposure_node = ""` or `gain_node = ""` say the camera has no such
control (then any change of it is refused, and the calibration's auto-exposure cannot run).
A camera without a software trigger free runs: grab() then returns the second frame that
arrives after the call, so the whole exposure follows it (a mirror written before the grab
is what the frame shows).  Every frame carries the producer's frame id (and the camera's time
stamp where the producer gives one); a gap in the ids counts as dropped frames, an incomplete
buffer as an incomplete frame, never passed on.  Tested against the simulated GenTL producer
that EMVA's `genicam` package ships (`viky.cti`, tests/test_genicam_camera.py).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
import warnings
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .aravis_camera import unpack
from .camera import MONO_BITS, CameraSettings, RawFrame, mono_format
from .errors import DeviceDisconnected, DeviceError, DeviceFault, DeviceTimeout, OutOfRange
from .machine_vision import MachineVisionCamera
from .ownership import DeviceClaim

log = logging.getLogger("aoctl.drivers.genicam")

DRAIN_S = 1e-3  # s: how long a free-running camera's held frames are waited for when they are let go
INSTALL = "pip install 'aoctl[genicam]' (and the camera vendor's GenTL producer, .cti)"


class GenICamCameraOptions(BaseModel):
    """[*_camera] options of `driver = "genicam"`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    producer: str = Field(description="path of the GenTL producer (.cti file), where its vendor installed it")
    serial_number: str | None = Field(None, description="the camera's serial number (None: the only camera)")
    user_name: str | None = Field(None, description="or its user-defined name (DeviceUserID)")
    pixel_format: Literal["Mono8", "Mono10", "Mono10p", "Mono12", "Mono12p", "Mono12Packed", "Mono16"] | None = Field(
        None, description="None: the camera's deepest mono format"
    )
    exposure_node: str = Field("ExposureTime", description="the exposure feature, us ('': the camera has none)")
    gain_node: str = Field("Gain", description="the gain feature, dB ('': the camera has none)")
    trigger_line: str = Field("Line1", description="the input line of trigger = 'hardware'")
    black_level: float | None = Field(None, description="BlackLevel in the camera's units (None: as it is)")
    binning: int = Field(1, ge=1, le=16, description="BinningHorizontal and BinningVertical (1: none)")
    buffers: int = Field(8, ge=2, le=256, description="frames the producer may hold before one is dropped")


class _Producers:
    """One harvesters Harvester per GenTL producer in this process, shared by the cameras behind it: a
    producer is a library loaded once per process, and a second Harvester on it sees no cameras."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._open: dict[str, list] = {}  # real path -> [Harvester, users]

    def take(self, producer: str):
        try:
            with warnings.catch_warnings():  # harvesters' import sets the process's warning filters: keep ours
                from harvesters.core import Harvester
        except ImportError:
            raise DeviceError(f"GenICam cameras need harvesters: {INSTALL}") from None
        if not os.path.isfile(producer):
            raise DeviceFault(f"{producer}: no such GenTL producer (.cti) file")
        key = os.path.realpath(producer)
        with self._lock:
            if key not in self._open:
                h = Harvester()
                try:
                    h.add_file(producer, check_existence=True)
                    h.update()
                except Exception as e:  # noqa: BLE001 - a producer that does not load: one line
                    h.reset()
                    raise DeviceFault(f"GenTL producer {producer} did not load: {_line(e)}") from None
                self._open[key] = [h, 0]
            entry = self._open[key]
            entry[1] += 1
            return entry[0]

    def give_back(self, producer: str) -> None:
        key = os.path.realpath(producer)
        with self._lock:
            entry = self._open.get(key)
            if entry is None:
                return
            entry[1] -= 1
            if entry[1] <= 0:
                del self._open[key]
                entry[0].reset()


PRODUCERS = _Producers()


def _info(device, name: str) -> str:
    """One field of a producer's device info ('' where the producer does not give it)."""
    try:
        return str(getattr(device, name) or "")
    except Exception:  # noqa: BLE001 - GenTL's NotAvailable, per field and per producer
        return ""


def list_cameras(producers: list[str]) -> list[dict[str, str]]:
    """Every camera the GenTL producers list (vendor, model, serial, user name, transport)."""
    found = []
    for producer in producers:
        h = PRODUCERS.take(producer)
        try:
            found += [
                {"stack": "genicam", "vendor": _info(d, "vendor"), "model": _info(d, "model"),
                 "serial": _info(d, "serial_number"), "user_id": _info(d, "user_defined_name"),
                 "interface": f"{_info(d, 'tl_type')} ({os.path.basename(producer)})"}
                for d in h.device_info_list
            ]  # fmt: skip
        finally:
            PRODUCERS.give_back(producer)
    return found


class GenICamCamera(MachineVisionCamera):
    """A camera behind a GenTL producer; frames are cropped by the camera itself (hardware ROI)."""

    stack = "genicam"

    def __init__(self, options: GenICamCameraOptions, settings: CameraSettings | None = None) -> None:
        super().__init__(options, settings)
        self._h = self._ia = None
        self._exposure_s: float | None = None
        self._fixed: dict[str, float] = {}  # what the settings had at open, for the controls the camera lacks
        self._software_trigger = False
        self._incomplete_unseen = 0  # incomplete frames since the last frame id: gaps they leave are not drops

    # --- open / close ------------------------------------------------------------------
    def _open_device(self) -> None:
        o = self.options
        self._h = PRODUCERS.take(o.producer)
        try:
            # the cameras the producer listed when it was loaded (a camera plugged in later is found
            # once every camera behind that producer in this process is closed)
            devices = list(self._h.device_info_list)
            if o.serial_number is not None:
                devices = [d for d in devices if _info(d, "serial_number") == o.serial_number]
            if o.user_name is not None:
                devices = [d for d in devices if _info(d, "user_defined_name") == o.user_name]
            wanted = o.serial_number or o.user_name
            if not devices:
                raise DeviceDisconnected(f"no GenICam camera {wanted or ''} found by {o.producer}".replace("  ", " "))
            if len(devices) > 1 and wanted is None:
                serials = ", ".join(_info(d, "serial_number") for d in devices)
                raise DeviceFault(f"{o.producer} lists {len(devices)} cameras ({serials}): give serial_number "
                                  "or user_name")  # fmt: skip
            self.serial = _info(devices[0], "serial_number") or _info(devices[0], "id_")
            self._claim = DeviceClaim.by_name(f"camera-genicam-{self.serial}", f"GenICam camera {self.serial}")
            try:
                self._ia = self._h.create({"serial_number": self.serial})
            except Exception as e:  # noqa: BLE001 - harvesters raises many kinds
                raise DeviceFault(f"GenICam camera {self.serial}: {_line(e)}") from None
            self._ia.num_buffers = o.buffers
            # harvesters gives an incomplete buffer back to the producer itself and tells only this callback
            self._ia.add_callback(self._ia.Events.INCOMPLETE_BUFFER, self._count_incomplete)
            self._select_format()
            if o.binning != 1:
                self._set_int("BinningHorizontal", o.binning, "binning")
                self._set_int("BinningVertical", o.binning, "binning")
            rows, cols = self._first("SensorHeight", "HeightMax"), self._first("SensorWidth", "WidthMax")
            if rows is None or cols is None:  # a producer without them: the largest ROI the camera takes
                rows, cols = self._node("Height").max, self._node("Width").max
            else:
                rows, cols = rows.value, cols.value
            self.sensor_shape = (int(rows) // o.binning, int(cols) // o.binning)
            if o.black_level is not None:
                self._set_float("BlackLevel", o.black_level, "black level")
            s = self._settings
            self._fixed = {"exposure_s": s.exposure_s, "gain": s.gain}
        except BaseException:
            self._do_close()
            raise

    def _do_close(self) -> None:
        ia, self._ia = self._ia, None
        if ia is not None:
            try:
                ia.stop()
                ia.destroy()
            except Exception as e:  # noqa: BLE001 - a camera gone mid-close must still release its claim
                log.warning("GenICam camera %s: close: %s", self.serial, _line(e))
        if self._h is not None:
            PRODUCERS.give_back(self.options.producer)
            self._h = None
        self._release_claim()

    # --- features ----------------------------------------------------------------------
    def _first(self, *names: str):
        """The first of `names` the camera has and can read, else None."""
        from genicam import genapi

        nodes = self._ia.remote_device.node_map
        for name in names:
            if name and nodes.has_node(name):
                node = nodes.get_node(name)
                if genapi.is_available(node) and genapi.is_readable(node):
                    return node
        return None

    def _node(self, name: str, what: str | None = None):
        node = self._first(name)
        if node is None:
            raise OutOfRange(
                f"GenICam camera {self.serial} has no {name}" + (f": it cannot set {what}" if what else "")
            )
        return node

    def _select_format(self) -> None:
        node = self._node("PixelFormat", "a mono pixel format")
        wanted = mono_format(list(node.symbolics), self.options.pixel_format, f"GenICam camera {self.serial}")
        node.value = wanted
        self.pixel_format, self.bit_depth = wanted, MONO_BITS[wanted]

    def _set_float(self, name: str, value: float, what: str) -> float:
        node = self._node(name, what)
        lo, hi = float(node.min), float(node.max)
        if not lo <= value <= hi:
            raise OutOfRange(f"GenICam camera {self.serial}: {what} {value:g} is outside its [{lo:g}, {hi:g}]")
        node.value = float(value)
        return float(node.value)

    def _set_int(self, name: str, value: int, what: str) -> None:
        node = self._node(name, what)
        lo, hi, inc = int(node.min), int(node.max), max(int(node.inc), 1)
        if not lo <= value <= hi or (value - lo) % inc:
            raise OutOfRange(f"GenICam camera {self.serial}: {what} {value} must lie in [{lo}, {hi}] in steps of {inc}")
        node.value = int(value)

    def _refuse_missing(self, key: str, value: float) -> None:
        """A control the camera has no node for (its option ''): refuse any change from what it was at open."""
        if not math.isclose(value, self._fixed[key]):
            raise OutOfRange(f"GenICam camera {self.serial} has no {key.split('_')[0]} control "
                             f"({key} stays {self._fixed[key]:g})")  # fmt: skip

    def _configure(self, settings: CameraSettings) -> None:
        if self._ia is None:
            return
        o = self.options
        self._ia.stop()  # geometry and trigger change only while the camera is not streaming
        self._exposure_s = None
        if o.exposure_node:
            self._exposure_s = self._set_float(o.exposure_node, settings.exposure_s * 1e6, "exposure (us)") * 1e-6
        else:
            self._refuse_missing("exposure_s", settings.exposure_s)
        if o.gain_node:
            self._set_float(o.gain_node, 20 * math.log10(settings.gain), "gain (dB)")
        else:
            self._refuse_missing("gain", settings.gain)
        rows, cols = self.sensor_shape
        roi = settings.roi
        x, y, w, h = (0, 0, cols, rows) if roi is None else (roi.x, roi.y, roi.width, roi.height)
        for name in ("OffsetX", "OffsetY"):  # first make room: the offsets' bounds follow the size
            if self._first(name) is not None:
                self._node(name).value = 0
        self._set_int("Width", w, "ROI width")
        self._set_int("Height", h, "ROI height")
        if x or self._first("OffsetX") is not None:
            self._set_int("OffsetX", x, "ROI x")
        if y or self._first("OffsetY") is not None:
            self._set_int("OffsetY", y, "ROI y")
        self._software_trigger = self._first("TriggerSoftware") is not None
        if settings.trigger == "hardware" or self._software_trigger:
            self._node("TriggerSelector", "a trigger").value = "FrameStart"
            self._node("TriggerMode", "a trigger").value = "On"
            source = "Software" if settings.trigger == "software" else o.trigger_line
            have = list(self._node("TriggerSource").symbolics)
            if source not in have:
                raise OutOfRange(f"GenICam camera {self.serial} has no trigger source {source}: {', '.join(have)}")
            self._node("TriggerSource").value = source
        elif self._first("TriggerMode") is not None:
            self._node("TriggerMode").value = "Off"
        self._last_id = None

    # --- frames ------------------------------------------------------------------------
    def _count_incomplete(self) -> None:
        self.incomplete += 1
        self._incomplete_unseen += 1

    def _start(self) -> None:
        if not self._ia.is_acquiring():
            self._ia.start()

    def trigger(self) -> None:
        try:
            self._start()
            if self._software_trigger:
                self._node("TriggerSoftware").execute()
        except DeviceError:
            raise
        except Exception as e:  # noqa: BLE001
            raise DeviceFault(f"GenICam camera {self.serial}: {_line(e)}") from None

    def _acquire(self, timeout_s: float) -> RawFrame:
        self._start()
        free_run = self._settings.trigger == "software" and not self._software_trigger
        if free_run:  # what the producer holds began before the call: let it go, and the frame under way
            while (old := self._ia.try_fetch(timeout=DRAIN_S)) is not None:
                self._take(old)
            self._take(self._fetch(timeout_s))
        return self._take(self._fetch(timeout_s), keep=True)

    def _fetch(self, timeout_s: float):
        """The next complete buffer; an incomplete one (counted by the callback) is waited past."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            incomplete = self.incomplete
            try:
                buffer = self._ia.try_fetch(timeout=left)  # (a timeout of 0 would wait for ever)
            except Exception as e:  # noqa: BLE001 - harvesters raises many kinds
                raise DeviceFault(f"GenICam camera {self.serial}: {_line(e)}") from None
            if buffer is not None:
                return buffer
            if self.incomplete == incomplete:
                break
        raise DeviceTimeout(f"GenICam camera {self.serial}: no frame within {timeout_s:g} s")

    def _take(self, buffer, keep: bool = False) -> RawFrame | None:
        """Count one buffer's id (dropped frames before it) and give it back; its frame if `keep`."""
        try:
            frame_id = int(buffer.module.frame_id)
            self._count_frame_id(frame_id, self._incomplete_unseen)
            self._incomplete_unseen = 0
            if not keep:
                return None
            c = buffer.payload.components[0]
            if c.data_format != self.pixel_format:
                raise DeviceFault(f"GenICam camera {self.serial}: a {c.data_format} frame, {self.pixel_format} set")
            shape = (int(c.height), int(c.width))
            data = np.asarray(c.data)
            if data.size == shape[0] * shape[1]:  # one value per pixel (harvesters unpacks the formats it knows)
                pixels = np.array(data.reshape(shape), copy=True)
            else:
                pixels = unpack(data.view(np.uint8), self.pixel_format, shape)
            try:
                stamp = float(buffer.timestamp_ns) * 1e-9
            except Exception:  # noqa: BLE001 - producers without time stamps (GenTL's NotAvailable)
                stamp = None
            return RawFrame(pixels, self._exposure_s, stamp, frame_id)
        finally:
            buffer.queue()

    def status(self) -> dict[str, Any]:
        return {**super().status(), "producer": self.options.producer}


def _line(e: Exception) -> str:
    return (str(e) or type(e).__name__).splitlines()[0]
