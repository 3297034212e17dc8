"""What the drivers of GenICam-standard cameras (pylon, Aravis, GenTL through harvesters) share.

Each crops on the camera (hardware ROI), reads a mono pixel format, is claimed by the camera's
serial number, and counts the frames it lost: `dropped` (gaps in the camera's own frame ids) and
`incomplete` (frames the transport did not complete, never passed on).
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from pydantic import BaseModel

from .camera import MONO_BITS, Camera, CameraSettings
from .errors import DeviceDisconnected
from .ownership import DeviceClaim

log = logging.getLogger("aoctl.drivers")


class MachineVisionCamera(Camera):
    """A machine-vision camera behind a vendor or standard stack; subclasses name their `stack`."""

    hardware_roi = True
    stack = ""

    def __init__(self, options: BaseModel, settings: CameraSettings | None = None) -> None:
        super().__init__(settings)
        self.options = options
        self.pixel_format: str | None = getattr(options, "pixel_format", None)
        self.bit_depth = MONO_BITS.get(self.pixel_format or "Mono12", 12)
        self.sensor_shape = (0, 0)
        self.serial: str | None = None
        self.dropped = 0
        self.incomplete = 0
        self._claim: DeviceClaim | None = None
        self._last_id: int | None = None  # the last frame id seen (None: a new stream)
        self.reopened = 0
        self._gone = threading.Event()  # the camera was lost: the next grab opens it again

    def _drop_device(self) -> None:
        """Let the SDK's objects go, keeping the claim (a camera that is gone, to be opened again)."""

    def _ensure_open(self) -> None:
        """After the camera was lost: open it again with its settings (same serial, the claim kept) if it
        answers; DeviceDisconnected while it does not."""
        if not self._gone.is_set():
            return
        self._drop_device()
        try:
            self._open_device()
            self._configure(self._settings)
        except DeviceDisconnected:
            raise DeviceDisconnected(f"{self.stack} camera {self.serial} is gone; waiting for it to answer "
                                     "again") from None  # fmt: skip
        self._gone.clear()
        self.reopened += 1
        log.warning("%s camera %s: opened again after it was lost", self.stack, self.serial)

    def _count_frame_id(self, frame_id: int, not_dropped: int = 0) -> None:
        """Note one frame id: a gap since the last one counts as dropped frames, less `not_dropped` (frames
        counted incomplete in between, which left the gap)."""
        if self._last_id is not None and frame_id > self._last_id + 1:
            self.dropped += max(frame_id - self._last_id - 1 - not_dropped, 0)
        self._last_id = frame_id

    def _release_claim(self) -> None:
        if self._claim is not None:
            self._claim.release()
            self._claim = None

    def status(self) -> dict[str, Any]:
        return {**super().status(), "stack": self.stack, "serial": self.serial, "dropped": self.dropped,
                "incomplete": self.incomplete, "reopened": self.reopened, "pixel_format": self.pixel_format,
                "binning": getattr(self.options, "binning", 1)}  # fmt: skip
