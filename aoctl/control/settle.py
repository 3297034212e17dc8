"""Frames that show the mirror's latest shape: taken after its settling time, never before.

A mirror driver declares how long its surface takes to settle after a confirmed write
(`MirrorDriver.settle_s`); the safety layer records when that is (`SafeMirror.settled_at`).  A frame
whose exposure may have started earlier (a free-running camera's buffered frame, a slow mirror) is
discarded and the next one taken.
"""

from __future__ import annotations

import time

from drivers.camera import Camera, Frame
from drivers.errors import DeviceTimeout
from drivers.safety import SafeMirror

MAX_DISCARDS = 8  # a camera that keeps delivering frames exposed before the mirror settled is a fault


def grab_settled(camera: Camera, mirror: SafeMirror, timeout_s: float = 2.0) -> tuple[Frame, int]:
    """The next frame exposed wholly after the mirror settled, and how many earlier ones were discarded."""
    wait = mirror.settled_at - time.monotonic()
    if wait > 0:
        time.sleep(wait)
    for discarded in range(MAX_DISCARDS + 1):
        frame = camera.grab(timeout_s)
        if frame.exposure_started >= mirror.settled_at:
            return frame, discarded
    raise DeviceTimeout(
        f"{type(camera).__name__}: {MAX_DISCARDS + 1} frames in a row were exposed before the mirror settled "
        f"({mirror.driver.settle_s:g} s after each write): is the camera delivering old buffered frames?"
    )
