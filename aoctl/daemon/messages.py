"""The command protocol: one pydantic model per request, the reply envelope, error codes.

Every request is one JSON object {"id": str, "cmd": str, ...arguments} in a single
ZeroMQ frame; every reply is {"id": same, "ok": true, "result": {...}} or
{"id": same, "ok": false, "error": {"code": str, "message": str}}.  An optional
"schema" field names the protocol version the client speaks; another one is refused.
`docs/daemon_protocol.md` and `docs/schema/` are generated from these models.
"""

from __future__ import annotations

import json
import math
import time
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from aoctl.core.errors import describe_validation_error

SCHEMA_VERSION = 1

# error codes of the reply envelope
BAD_REQUEST = "bad_request"  # not JSON, not an object, wrong or missing fields
UNKNOWN_COMMAND = "unknown_command"
TOO_LARGE = "too_large"
SCHEMA_MISMATCH = "schema_version"
NOT_CONTROLLER = "not_controller"  # another client holds control
BUSY = "busy"  # a job holds the devices
NOT_READY = "not_ready"  # e.g. no interaction matrix yet
NOT_FOUND = "not_found"
OUT_OF_RANGE = "out_of_range"  # the safety layer refused
DEVICE_ERROR = "device_error"  # a driver reported a fault, timeout or lost link
SHUTTING_DOWN = "shutting_down"
NOT_AUTHORIZED = "not_authorized"  # a CURVE key removed from authorized_clients since it connected
INTERNAL = "internal"
ERROR_CODES = (BAD_REQUEST, UNKNOWN_COMMAND, TOO_LARGE, SCHEMA_MISMATCH, NOT_CONTROLLER, BUSY, NOT_READY, NOT_FOUND,
               OUT_OF_RANGE, DEVICE_ERROR, SHUTTING_DOWN, NOT_AUTHORIZED, INTERNAL, "cancelled")  # fmt: skip

MAX_REFERENCE_MODES = 200  # the schema's bound; the daemon refuses more than its loop's [loop] reference_modes
Coefficient = Annotated[float, Field(ge=-10.0, le=10.0, description="waves; beyond 10 is a mistake, not an NCPA")]
Coefficients = Annotated[
    list[Coefficient], Field(max_length=MAX_REFERENCE_MODES, description="Noll coefficients j = 1.., waves")
]
Diversity = Annotated[float, Field(ge=-5.0, le=5.0, description="waves of Z_4; the mirror makes a few at most")]


class _Request(BaseModel):
    # strict: a bool or a string is not a number, a number is not a string (no coercion at all)
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    id: str = Field(min_length=1, max_length=128, description="echoed in the reply")
    schema_: int | None = Field(None, alias="schema", description=f"protocol version; {SCHEMA_VERSION} if given")


class Status(_Request):
    """Daemon, loop, mirror, job and control state; never waits for the devices."""

    cmd: Literal["status"]


class Describe(_Request):
    """Discovery: the daemon's version and schema, its commands (with what each does), topics and error codes."""

    cmd: Literal["describe"]


class LoopStart(_Request):
    cmd: Literal["loop.start"]


class LoopStop(_Request):
    cmd: Literal["loop.stop"]


class LoopGain(_Request):
    """Integrator gain and leak of the running or next loop."""

    cmd: Literal["loop.gain"]
    gain: float = Field(gt=0, le=1)
    leak: float | None = Field(None, ge=0, lt=1)


class MirrorFlat(_Request):
    """Stop the loop and hold the flat channel alone (loop and calibration channels cleared)."""

    cmd: Literal["mirror.flat"]


class MirrorSafe(_Request):
    """Stop the loop and ramp every electrode to the safe voltage."""

    cmd: Literal["mirror.safe"]


class MirrorGet(_Request):
    """The applied voltages and the channels (V)."""

    cmd: Literal["mirror.get"]


class WfsSlopes(_Request):
    """The latest Shack-Hartmann slopes (px), from the running loop or a fresh frame."""

    cmd: Literal["wfs.slopes"]


class WfsWavefront(_Request):
    """The latest wavefront at the WFS: Noll coefficients (waves) fitted to the slopes."""

    cmd: Literal["wfs.wavefront"]


class ReferenceGet(_Request):
    cmd: Literal["reference.get"]


class ReferenceSet(_Request):
    """A new WFS reference, as Noll coefficients (waves); saved before the reply."""

    cmd: Literal["reference.set"]
    coefficients: Coefficients
    note: str = Field("", max_length=200)


class ReferenceReset(_Request):
    """Back to the flat-wavefront reference (all coefficients 0)."""

    cmd: Literal["reference.reset"]


class ReferenceHistory(_Request):
    cmd: Literal["reference.history"]
    limit: int = Field(20, ge=1, le=1000)


class ReferenceRestore(_Request):
    """Back to an earlier reference: `back` 1 is the one before the current, as reference.history lists them;
    saved as a new record that names the one it restored."""

    cmd: Literal["reference.restore"]
    back: int = Field(ge=1, le=1000)


class ShotFreeze(_Request):
    """Freeze the mirror at its present voltages for a shot: the loop pauses, no job starts, for `window_s`;
    the shot and the state it froze are recorded. Refused while a job runs (the shot would corrupt it)."""

    cmd: Literal["shot.freeze"]
    shot_id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:/-]+$")
    window_s: float = Field(gt=0, le=600, description="seconds the mirror stays frozen")


class ShotRelease(_Request):
    """End the freeze before its window is over (the loop resumes if it ran before)."""

    cmd: Literal["shot.release"]


class InteractionMeasure(_Request):
    """Job: push-pull interaction matrix; the control matrix follows; both saved."""

    cmd: Literal["interaction.measure"]


class DiversityAcquire(_Request):
    """Job: the loop holds reference + alpha Z_4 for each alpha, focal frames are averaged and saved."""

    cmd: Literal["diversity.acquire"]
    diversity: list[Diversity] | None = Field(None, min_length=1, max_length=16, description="waves of Z_4")
    frames_per_plane: int | None = Field(None, ge=1, le=1000)


class Calibrate(_Request):
    """Job: the NCPA calibration; the best reference is kept and saved, the history extended."""

    cmd: Literal["calibrate"]
    iterations: int | None = Field(None, ge=1, le=100)
    modes: int | None = Field(None, ge=4, le=200)
    gain: float | None = Field(None, gt=0, le=1.5)


class CalibrationHistory(_Request):
    cmd: Literal["calibration.history"]
    limit: int = Field(20, ge=1, le=1000)


class JobStatus(_Request):
    """One job by id, or all recent ones."""

    cmd: Literal["job.status"]
    job: str | None = Field(None, max_length=64)


class JobCancel(_Request):
    cmd: Literal["job.cancel"]
    job: str = Field(max_length=64)


class ControlTake(_Request):
    """Become the one client allowed to move the mirror; `force` takes it from another."""

    cmd: Literal["control.take"]
    force: bool = False


class ControlRelease(_Request):
    cmd: Literal["control.release"]


class TelemetryFrames(_Request):
    """Publish WFS frames on the telemetry topic "frame": every `wfs_every` loop steps (0: off),
    binned `binning` x `binning` (summed)."""

    cmd: Literal["telemetry.frames"]
    wfs_every: int = Field(ge=0, le=100000)
    binning: int = Field(4, ge=1, le=64)


class Shutdown(_Request):
    """Stop the loop, ramp the mirror to safe, flush the state and exit."""

    cmd: Literal["shutdown"]


REQUESTS = (
    Status,
    Describe,
    LoopStart,
    LoopStop,
    LoopGain,
    MirrorFlat,
    MirrorSafe,
    MirrorGet,
    WfsSlopes,
    WfsWavefront,
    ReferenceGet,
    ReferenceSet,
    ReferenceReset,
    ReferenceHistory,
    ReferenceRestore,
    ShotFreeze,
    ShotRelease,
    InteractionMeasure,
    DiversityAcquire,
    Calibrate,
    CalibrationHistory,
    JobStatus,
    JobCancel,
    ControlTake,
    ControlRelease,
    TelemetryFrames,
    Shutdown,
)
COMMANDS: dict[str, type[_Request]] = {r.model_fields["cmd"].annotation.__args__[0]: r for r in REQUESTS}
# commands that move the mirror or change what it will do: refused while another client holds control
# (mirror.safe is not among them: any client may bring the mirror to safe, and is logged doing so; nor is
# shot.freeze, which only holds the mirror still: a facility's timing system freezes it without control)
CONTROLLING = frozenset(
    {
        "loop.start",
        "loop.stop",
        "loop.gain",
        "mirror.flat",
        "reference.set",
        "reference.reset",
        "reference.restore",
        "shot.release",
        "interaction.measure",
        "diversity.acquire",
        "calibrate",
        "job.cancel",
        "shutdown",
    }
)


class ErrorInfo(BaseModel):
    code: str
    message: str


class Reply(BaseModel):
    """The reply envelope: `result` when ok, `error` when not."""

    id: str | None = Field(description="the request's id; null when the request had none readable")
    time: float = Field(description="Unix time of the reply, seconds")
    ok: bool
    result: dict[str, Any] | None = None
    error: ErrorInfo | None = None


class ProtocolError(Exception):
    """A request that cannot be served: carries the reply's error code."""

    def __init__(self, code: str, message: str, rid: str | None = None) -> None:
        super().__init__(message)
        self.code, self.rid = code, rid


class _NonFinite(float):
    """A NaN/Infinity literal or an overflowing number, kept while parsing so the id can still be read."""


def _constant(name: str) -> _NonFinite:
    return _NonFinite("nan")


def _number(text: str) -> float:
    x = float(text)
    return x if math.isfinite(x) else _NonFinite("nan")


MAX_INTEGER_DIGITS = 30  # beyond any count this protocol takes; Python refuses past 4300 digits and loses the id


def _integer(text: str) -> int | float:
    return int(text) if len(text) <= MAX_INTEGER_DIGITS else _NonFinite("inf")


def _non_finite(doc: Any, where: str = "") -> str | None:
    """The first field of `doc` holding a non-finite number, or None."""
    if isinstance(doc, _NonFinite):
        return where or "(top level)"
    if isinstance(doc, dict):
        items = doc.items()
    elif isinstance(doc, list):
        items = ((f"{i}", v) for i, v in enumerate(doc))
    else:
        return None
    for key, value in items:
        found = _non_finite(value, f"{where}.{key}" if where else str(key))
        if found:
            return found
    return None


def readable_id(payload: bytes) -> str | None:
    """The request's id if the frame parses as a JSON object with a string id, else None (for replies that
    refuse the frame itself, such as too_large; a frame reaching here is at most 4 x max_message_bytes)."""
    try:
        doc = json.loads(payload, parse_constant=_constant, parse_float=_number, parse_int=_integer)
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None
    rid = doc.get("id") if isinstance(doc, dict) else None
    return rid if isinstance(rid, str) and 0 < len(rid) <= 128 else None


def parse_request(payload: bytes) -> tuple[str | None, _Request]:
    """(id, request) from one frame; ProtocolError (with whatever id could be read) otherwise."""
    try:
        doc = json.loads(payload, parse_constant=_constant, parse_float=_number, parse_int=_integer)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise ProtocolError(BAD_REQUEST, f"not JSON: {e}") from None
    except ValueError as e:
        raise ProtocolError(BAD_REQUEST, str(e)) from None
    if not isinstance(doc, dict):
        raise ProtocolError(BAD_REQUEST, f"a request is a JSON object, got {type(doc).__name__}")
    rid = doc.get("id") if isinstance(doc.get("id"), str) and 0 < len(doc["id"]) <= 128 else None
    bad = _non_finite(doc)
    if bad:
        raise ProtocolError(
            BAD_REQUEST,
            f"{bad}: not a finite number (or more than {MAX_INTEGER_DIGITS} digits); requests carry finite numbers",
            rid,
        )
    cmd = doc.get("cmd")
    if not isinstance(cmd, str):
        raise ProtocolError(BAD_REQUEST, "missing string field 'cmd'", rid)
    if cmd not in COMMANDS:
        raise ProtocolError(UNKNOWN_COMMAND, f"unknown command {cmd[:64]!r} (commands: {', '.join(COMMANDS)})", rid)
    schema = doc.get("schema")
    if schema is not None and (type(schema) is not int or schema != SCHEMA_VERSION):
        raise ProtocolError(SCHEMA_MISMATCH, f"this daemon speaks schema {SCHEMA_VERSION}, got {schema!r}", rid)
    try:
        return rid, COMMANDS[cmd].model_validate(doc)
    except ValidationError as e:
        raise ProtocolError(BAD_REQUEST, f"{cmd}: {describe_validation_error(e)}", rid) from None


def ok_reply(rid: str | None, result: BaseModel | dict) -> bytes:
    body = result.model_dump(mode="json") if isinstance(result, BaseModel) else result
    reply = {"id": rid, "time": time.time(), "ok": True, "result": body}
    try:  # most results are plain JSON already: one pass, no conversion
        return json.dumps(reply, allow_nan=False).encode()
    except (TypeError, ValueError):  # numpy values, or NaN/inf (sent as null)
        reply["result"] = to_json(body)
        return json.dumps(reply, allow_nan=False).encode()


def error_reply(rid: str | None, code: str, message: str) -> bytes:
    error = {"code": code, "message": message[:2000]}
    return json.dumps({"id": rid, "time": time.time(), "ok": False, "error": error}).encode()


def to_json(x: Any) -> Any:
    """Plain JSON values: numpy arrays and scalars converted, NaN and infinities as null (not yet measured)."""
    if isinstance(x, dict):
        return {str(k): to_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [to_json(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_json(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
