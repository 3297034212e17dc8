"""The telemetry messages, one model per topic (docs/schema/daemon.json is generated from them).

Every message is two frames: the topic, then a JSON object with "topic", "time" (Unix
seconds), "seq" (per topic, from 0: a subscriber sees its losses as gaps) and the fields
below.  Numbers not measured yet (before the first loop step) are null.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid")

    time: float = Field(description="Unix time, seconds")
    seq: int = Field(ge=0, description="per topic, counting from 0 at daemon start: a gap is a lost message")


class LoopStats(BaseModel):
    """The loop statistics: on the "loop" topic and in `status`."""

    model_config = ConfigDict(extra="forbid")

    running: bool = Field(description="the loop is closed: by the loop thread, or by a job's own steps")
    driven_by: str | None = Field(
        None, description="the job whose steps close the loop now (calibrate, diversity.acquire); null: the loop's own"
    )
    steps: int
    residual_rms_px: float | None = Field(description="RMS slope error before the command, px; null before a step")
    residual_rms_waves: float | None = Field(description="RMS of that error's Noll j >= 4 fit, waves")
    rate_hz: float | None
    latency_ms: float | None = Field(description="WFS frame delivered -> mirror command applied")
    saturations: int = Field(description="steps whose command was projected into the safety limits")
    valid_subapertures: int
    gain: float
    leak: float


class LoopMessage(_Message, LoopStats):
    """Topic "loop": the loop statistics, at [daemon] telemetry_rate_hz while the loop runs."""

    topic: Literal["loop"]


class EventMessage(_Message):
    """Topic "event": loop started/stopped, faults, limits hit, control, the allow-list read again
    (security), reference, jobs, daemon."""

    model_config = ConfigDict(extra="allow")

    topic: Literal["event"]
    kind: Literal[
        "loop", "fault", "limits", "control", "security", "reference", "mirror", "shot", "job", "state", "daemon"
    ]
    level: Literal["info", "warning", "error"]
    message: str


class CalibrationMessage(_Message):
    """Topic "calibration": started, each iteration (the fields of an iteration result), done with the
    result, or ended without a result."""

    model_config = ConfigDict(extra="allow")

    topic: Literal["calibration"]
    job: str
    state: Literal["started", "iteration", "done", "ended without a result"]


class JobMessage(_Message):
    """Topic "job": a job started or ended."""

    topic: Literal["job"]
    job: str
    kind: str
    state: Literal["running", "done", "failed", "cancelled"]
    error: dict[str, str] | None = None


class FrameMessage(_Message):
    """Topic "frame" (after `telemetry.frames`): three frames, the topic, this header, then the pixels
    as raw little-endian bytes of `dtype` in C order, `shape` = (rows, cols) after binning."""

    topic: Literal["frame"]
    camera: Literal["wfs"]
    frame_number: int
    shape: tuple[int, int]
    dtype: Literal["<u4"]
    binning: int
    exposure_s: float


class HeartbeatMessage(_Message):
    """Topic "heartbeat": every second, whatever the daemon is doing (an idle daemon is not a dead one)."""

    topic: Literal["heartbeat"]
    uptime_s: float
    loop_running: bool
    loop_thread_alive: bool
    mirror_state: Literal["known", "unknown"]
    job: str | None = Field(description="the running job's id")
    fault: str | None


TOPIC_MODELS: dict[str, type[_Message]] = {
    "heartbeat": HeartbeatMessage,
    "loop": LoopMessage,
    "event": EventMessage,
    "calibration": CalibrationMessage,
    "job": JobMessage,
    "frame": FrameMessage,
}
