"""A simulated camera whose frames travel through a real camera stack.

The simulator renders each frame (exposure, gain, noise and the bench's clock as its own camera
would), an emulated camera of a vendor stack shows it (pylon's camera emulation plays image files:
drivers.pylon_camera.PylonCamera.play), and the frame comes back through that stack's SDK with the
camera's own time stamp and frame id.  The calibration and the loop then run on frames the real
transport, pixel format and driver have handled, which no test of the driver alone shows.
"""

from __future__ import annotations

from typing import Any

from drivers.camera import Camera, CameraSettings, RawFrame, Roi
from drivers.errors import DeviceFault


class PlayedCamera(Camera):
    """`rendered` (a simulated camera) seen through `stack` (an emulated camera with `play(pixels)`)."""

    hardware_roi = True  # the rendered camera crops

    def __init__(self, rendered: Camera, stack: Camera) -> None:
        super().__init__(rendered.settings)
        if not hasattr(stack, "play"):
            raise DeviceFault(f"{type(stack).__name__} cannot play frames: it is not an emulated camera")
        self.rendered, self.stack = rendered, stack
        self.sensor_shape = tuple(rendered.sensor_shape)
        self.bit_depth = rendered.bit_depth

    def _open_device(self) -> None:
        self.rendered.open()
        try:
            self.stack.open()
            if self.stack.bit_depth < self.bit_depth:
                raise DeviceFault(f"the emulated camera's {self.stack.bit_depth} bits cannot carry the "
                                  f"simulated camera's {self.bit_depth}")  # fmt: skip
        except BaseException:
            self._do_close()
            raise

    def _do_close(self) -> None:
        try:
            self.stack.close()
        finally:
            self.rendered.close()

    def _configure(self, settings: CameraSettings) -> None:
        self.rendered.configure(**settings.model_dump())
        rows, cols = self.rendered.frame_shape
        # the emulated camera's own exposure and gain are set as asked (its stamps report them); its frame
        # is the rendered one's size, whatever its sensor
        self.stack.configure(exposure_s=settings.exposure_s, gain=settings.gain, roi=Roi(width=cols, height=rows),
                             trigger="software")  # fmt: skip

    def _acquire(self, timeout_s: float) -> RawFrame:
        made = self.rendered.grab(timeout_s)
        self.stack.play(made.pixels)
        seen = self.stack.grab(timeout_s)
        if seen.pixels.shape != made.pixels.shape:
            raise DeviceFault(f"the emulated camera returned a {seen.pixels.shape} frame for {made.pixels.shape}")
        return RawFrame(seen.pixels, made.exposure_s, seen.device_timestamp, seen.device_frame_number,
                        made.exposure_started)  # fmt: skip

    def status(self) -> dict[str, Any]:
        return {**super().status(), "simulated": True, "through": self.stack.status()}
