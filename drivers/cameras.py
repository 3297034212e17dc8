"""Camera drivers: OpenCV capture devices and a replay camera for recorded frames (GenICam: genicam_camera.py)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from aoctl.core.errors import InputError
from aoctl.core.files import IMAGE_SUFFIXES, read_image, read_npz

from .camera import Camera, CameraSettings
from .errors import DeviceDisconnected, DeviceError, DeviceTimeout
from .ownership import DeviceClaim


class OpenCVCameraOptions(BaseModel):
    """A V4L2 index or path, a GStreamer pipeline, a URL, or a video file / image sequence (img_%04d.png)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    source: int | str = 0
    bit_depth: int = Field(8, description="8, or 16 for cameras/files that deliver 16-bit frames")
    exposure_scale: float = Field(1.0, gt=0, description="CAP_PROP_EXPOSURE units per second of exposure")
    set_properties: bool = Field(True, description="push exposure and gain to the device")


def v4l2_node(source: int | str) -> str | None:
    """The V4L2 device node an OpenCV source names (an index, or a /dev path with its symlinks resolved);
    None for files, URLs and pipelines, which no other process can take from us."""
    if isinstance(source, int):
        return f"/dev/video{source}"
    return os.path.realpath(source) if source.startswith("/dev/") else None


class OpenCVCamera(Camera):
    """Any source cv2.VideoCapture opens; colour frames are converted to grey.  A V4L2 device is claimed by
    its node (drivers/ownership.py): two processes never drive one camera."""

    def __init__(self, config: OpenCVCameraOptions, settings: CameraSettings | None = None) -> None:
        super().__init__(settings)
        self.config = config
        self.bit_depth = config.bit_depth
        self._cap = None
        self._claim: DeviceClaim | None = None
        self.sensor_shape = (0, 0)

    def _open_device(self) -> None:
        node = v4l2_node(self.config.source)
        if node is not None:
            self._claim = DeviceClaim.by_name(f"camera-v4l2-{node}", f"camera {node}")
        try:
            self._open_capture()
        except BaseException:
            self._do_close()
            raise

    def _open_capture(self) -> None:
        import cv2

        src = self.config.source
        sequence = isinstance(src, str) and "%" in src  # img_%04d.png: the image-sequence backend keeps 16 bit
        cap = cv2.VideoCapture(src, cv2.CAP_IMAGES if sequence else cv2.CAP_ANY)
        if not cap.isOpened():
            raise DeviceDisconnected(f"OpenCV cannot open camera source {src!r}")
        if self.config.bit_depth > 8 and not sequence:
            cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)  # deliver Y16 and similar raw formats as they are
        self._cap = cap
        rows = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        cols = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.sensor_shape = (rows, cols)

    def _do_close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        if self._claim is not None:
            self._claim.release()
            self._claim = None

    def _configure(self, settings: CameraSettings) -> None:
        import cv2

        if self._cap is None or not self.config.set_properties:
            return
        # not every backend honours these; the frame metadata keeps what was asked
        self._cap.set(cv2.CAP_PROP_EXPOSURE, settings.exposure_s * self.config.exposure_scale)
        self._cap.set(cv2.CAP_PROP_GAIN, settings.gain)

    def _acquire(self, timeout_s: float) -> np.ndarray:
        import cv2

        ok, frame = self._cap.read()
        if not ok or frame is None:
            raise DeviceTimeout(f"OpenCV source {self.config.source!r} delivered no frame (end of stream or timeout)")
        if frame.ndim == 3:
            frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.shape[2] == 3 else frame[..., 0]
        want = np.uint8 if self.bit_depth <= 8 else np.uint16
        if frame.dtype != want:
            raise DeviceError(f"OpenCV source delivered {frame.dtype} frames, configured for {self.bit_depth} bit")
        self.sensor_shape = frame.shape
        return frame


class ReplayCameraOptions(BaseModel):
    """Recorded frames: a folder of TIFF/PNG files (sorted by name), or an .npz with `frames` (N, H, W)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    path: str
    loop: bool = Field(True, description="start again after the last frame")
    bit_depth: int | None = Field(None, description="None: 8 for uint8 frames, else 16")


class ReplayCamera(Camera):
    """Serves recorded frames one by one, for offline runs of the loop and the calibration."""

    def __init__(self, config: ReplayCameraOptions, settings: CameraSettings | None = None) -> None:
        super().__init__(settings)
        self.config = config
        self._frames: list = []
        self._next = 0
        self.sensor_shape = (0, 0)
        self.bit_depth = config.bit_depth or 16

    def _open_device(self) -> None:
        p = Path(self.config.path)
        if p.is_dir():
            files = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise InputError(f"{p}: no TIFF or PNG frames in the folder")
            frames = [read_image(q) for q in files]
        elif p.suffix == ".npz" and p.is_file():
            z = read_npz(p, "an .npz replay")
            if "frames" not in z:
                raise InputError(f"{p}: an .npz replay needs an array 'frames' (N, H, W)")
            frames = list(z["frames"])
        else:
            raise InputError(f"{p}: not a folder of frames or an .npz file")
        shapes = {f.shape for f in frames}
        if len(shapes) != 1 or len(next(iter(shapes))) != 2:
            raise InputError(f"{p}: frames must all be 2-D and of one shape, got {sorted(shapes)}")
        self._frames = frames
        self.sensor_shape = frames[0].shape
        if self.config.bit_depth is None:
            self.bit_depth = 8 if frames[0].dtype == np.uint8 else 16
        self._next = 0

    def _do_close(self) -> None:
        self._frames = []

    def _configure(self, settings: CameraSettings) -> None:
        pass

    def _acquire(self, timeout_s: float) -> np.ndarray:
        if self._next >= len(self._frames):
            if not self.config.loop:
                raise DeviceTimeout(f"replay {self.config.path}: no frames left ({len(self._frames)} served)")
            self._next = 0
        frame = self._frames[self._next]
        self._next += 1
        return frame
