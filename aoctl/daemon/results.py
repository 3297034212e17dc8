"""The result of every daemon command, as a model: what `result` of an ok reply holds.

docs/schema/daemon.json carries their JSON Schema ("results", and "job_results" for what a
finished job's `result` holds).  Numbers not yet measured (a loop that has not stepped) are
null.  A newer daemon may add fields; a client ignores the ones it does not know.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

from aoctl.control.calibration_result import CalibrationResult

from .jobs import JobInfo
from .state import CalibrationRecord, ReferenceRecord, ShotRecord
from .topics import LoopStats


class _Result(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DaemonInfo(_Result):
    version: str
    schema_: int = Field(alias="schema", description="the protocol's schema version")
    pid: int
    uptime_s: float


class LoopStatus(LoopStats):
    interaction_matrix: bool
    modes_kept: int | None


class MirrorStatus(_Result):
    electrodes: int
    writes: int
    state: Literal["known", "unknown"]
    unknown: str | None = Field(description="why the state is unknown; null when known")
    max_abs_v: float | None
    safe_v: float
    controller: dict[str, Any] = Field(description="what the controller guards itself (watchdog, limits, arming)")


class ReferenceSummary(_Result):
    rms_waves: float
    source: str
    time: float


class StrehlStatus(_Result):
    estimate: float = Field(
        description="the latest calibration's estimated Strehl ratio of the reference it left on the loop"
    )
    uncertainty: float | None = Field(
        description="one standard deviation of the estimate (aoctl/control/strehl.py); null: not known (one frame "
        "per plane, or a record older than the uncertainty)"
    )
    time: float
    age_s: float
    job: str
    run_dir: str


class RunningJob(_Result):
    job: str
    kind: str
    progress: float


class ShotStatus(_Result):
    id: str
    remaining_s: float


class ShotReleased(_Result):
    shot: str
    running: bool = Field(description="the loop runs again")


class TelemetryCounts(_Result):
    sent: int
    dropped: int


class ControlInfo(_Result):
    holder: str | None
    you: str
    you_hold: bool
    lease_left_s: float | None


class CameraCounts(_Result):
    open: bool
    frames: int = Field(description="frames this daemon's process grabbed from it")
    dropped: int | None = Field(description="frames the camera sent that never arrived (gaps in its frame ids)")
    incomplete: int | None = Field(description="frames that arrived incomplete and were not passed on")
    reopened: int | None = Field(description="times the driver opened it again after it was lost")


class CameraStatus(_Result):
    wfs: CameraCounts
    focal: CameraCounts


class TipTiltStatus(_Result):
    measured: bool = Field(description="its interaction is measured: it holds the tilt (else the mirror does)")
    position_urad: list[float] | None = Field(description="where it was last driven, urad (x, y); null: not yet")
    moves: int
    saturations: int = Field(description="loop steps whose mount position was clipped at its limits")
    limits_urad: dict[str, list[float]]


class StatusResult(_Result):
    daemon: DaemonInfo
    loop: LoopStatus
    mirror: MirrorStatus
    simulated: list[str]
    reference: ReferenceSummary
    strehl: StrehlStatus | None
    job: RunningJob | None
    fault: str | None
    shot: ShotStatus | None = Field(description="while the mirror is frozen for a shot")
    telemetry: TelemetryCounts
    cameras: CameraStatus = Field(description="each camera's frame counts, as its driver reports them")
    tiptilt: TipTiltStatus | None = Field(None, description="the tip/tilt mount ([tiptilt]); null: none configured")
    control: ControlInfo


class TelemetryTopics(_Result):
    topics: list[str]
    frame_topics: list[str]


class DescribeResult(_Result):
    version: str
    schema_: int = Field(alias="schema")
    commands: dict[str, str]
    controlling: list[str]
    telemetry: TelemetryTopics
    error_codes: list[str]


class Running(_Result):
    running: bool


class GainResult(_Result):
    gain: float
    leak: float


class MirrorResult(_Result):
    applied_v: list[float] | None = Field(description="what the mirror holds, V; null while its state is unknown")
    state: Literal["known", "unknown"]
    channels: dict[str, list[float]] = Field(description="each channel's share of the command, V")


class SafeResult(_Result):
    pending: bool = Field(description="true: a job runs; it was cancelled and the ramp follows when it ends")
    job: str | None = None
    applied_v: list[float] | None = None
    state: Literal["known", "unknown"] | None = None
    channels: dict[str, list[float]] | None = None


class SlopesResult(_Result):
    slopes_row_px: list[float]
    slopes_col_px: list[float]
    valid: list[bool]
    reference_row_px: list[float]
    reference_col_px: list[float]
    spot_row_px: list[float] = Field(description="where each subaperture's spot sits at zero slope, sensor px")
    spot_col_px: list[float]


class WavefrontResult(_Result):
    coefficients: list[float] = Field(description="measured, Noll j = 1.., waves, piston 0")
    error_coefficients: list[float] = Field(description="measured minus the reference")
    error_rms_waves: float
    valid_subapertures: int


class ReferenceHistoryResult(_Result):
    history: list[ReferenceRecord]


class CalibrationHistoryResult(_Result):
    runs: list[CalibrationRecord]


class JobList(_Result):
    jobs: list[JobInfo]


class FramesResult(_Result):
    wfs_every: int
    binning: int


class HolderResult(_Result):
    holder: str | None


class ShutdownResult(_Result):
    stopping: bool


RESULTS: dict[str, Any] = {
    "status": StatusResult,
    "describe": DescribeResult,
    "loop.start": Running,
    "loop.stop": Running,
    "loop.gain": GainResult,
    "mirror.flat": MirrorResult,
    "mirror.safe": SafeResult,
    "mirror.get": MirrorResult,
    "wfs.slopes": SlopesResult,
    "wfs.wavefront": WavefrontResult,
    "reference.get": ReferenceRecord,
    "reference.set": ReferenceRecord,
    "reference.reset": ReferenceRecord,
    "reference.history": ReferenceHistoryResult,
    "reference.restore": ReferenceRecord,
    "shot.freeze": ShotRecord,
    "shot.release": ShotReleased,
    "interaction.measure": JobInfo,
    "diversity.acquire": JobInfo,
    "calibrate": JobInfo,
    "calibration.history": CalibrationHistoryResult,
    "job.status": JobInfo | JobList,
    "job.cancel": JobInfo,
    "telemetry.frames": FramesResult,
    "control.take": HolderResult,
    "control.release": HolderResult,
    "shutdown": ShutdownResult,
}


class InteractionResult(_Result):
    modes_kept: int
    singular_values: list[float]
    noise_floor: float = Field(
        description="the matrix's noise along a mode, RMS over the modes, times "
        "aoctl.control.control_matrix.NOISE_MARGIN, px/V: a mode is kept only above its own noise times that margin"
    )
    dropped_for_noise: int = Field(
        description="real-looking modes (above NOTABLE_MODE_SHARE of the largest) dropped as within that noise"
    )


class DiversityResult(_Result):
    path: str = Field(description="planes.npz: images (K, H, W) averaged, frames, diversity")
    diversity: list[float]
    background_adu: list[float]
    exposures_s: list[float]
    strehl: float
    strehl_uncertainty: float | None = Field(description="one standard deviation of strehl; null: not known")
    true_strehl: float | None


class CalibrateResult(CalibrationResult):
    model_config = ConfigDict(extra="forbid")

    plots: list[str]


JOB_RESULTS: dict[str, type[BaseModel]] = {
    "interaction.measure": InteractionResult,
    "diversity.acquire": DiversityResult,
    "calibrate": CalibrateResult,
}


def result_schema(cmd: str) -> dict:
    """The JSON Schema of `cmd`'s result."""
    return TypeAdapter(RESULTS[cmd]).json_schema(by_alias=True)


def check_result(cmd: str, result: Any) -> None:
    """Raise pydantic's ValidationError unless `result` (decoded JSON) is what `cmd` returns; a finished
    job's own result is checked against JOB_RESULTS too."""
    TypeAdapter(RESULTS[cmd]).validate_python(result)
    if cmd == "job.status" and isinstance(result, dict) and result.get("state") == "done":
        model = JOB_RESULTS.get(result.get("kind"))
        if model is not None:
            model.model_validate(result["result"])
