"""What the drivers of GenICam-standard cameras (pylon, Aravis, GenTL through harvesters) share.

Each crops on the camera (hardware ROI), reads a mono pixel format, is claimed by the camera's
serial number, and counts the frames it lost: `dropped` (gaps in the camera's own frame ids) and
`incomplete` (frames the transport did not complete, never passed on).
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel

from .camera import MONO_BITS, Camera, CameraSettings
from .ownership import DeviceClaim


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
                "incomplete": self.incomplete, "pixel_format": self.pixel_format,
                "binning": getattr(self.options, "binning", 1)}  # fmt: skip
