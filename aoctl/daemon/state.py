"""The daemon's persistent state in its state directory, written atomically.

state.json: the current reference (Noll coefficients, waves), the history of reference
changes, of calibration runs and of the shots the mirror was frozen for.  matrices.npz: the
interaction matrix (slopes px per volt) and the control matrix (volts per px) with the SVD modes kept.  Each file is
replaced by temporary file + fsync + rename, so a kill -9 at any moment leaves the old
or the new version.  A file that exists but cannot be read is an error at start: the
daemon never runs on a guessed reference, and never overwrites what it could not read.

state.json carries its schema's version.  A file of an older version is migrated on load, step
by step (MIGRATIONS, each with a note of what changed, logged), after a copy of it is kept as
state.json.v<N>; one of a newer version (written by a newer aoctl) is refused, never guessed at.
"""

from __future__ import annotations

import io
import json
import logging
import shutil
import threading
import time
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from aoctl.core.errors import InputError, describe_validation_error
from aoctl.core.files import atomic_write, read_npz

from .messages import Coefficients

STATE_VERSION = 2
log = logging.getLogger("aoctl.state")


def _v1_to_v2(doc: dict) -> dict:
    for record in doc.get("calibrations", []):
        if isinstance(record, dict):
            record.setdefault("final_strehl_uncertainty", None)
    return doc


# version N -> N + 1: the change, and what it says of the old file's contents
MIGRATIONS = {
    1: (_v1_to_v2, "calibration records carry final_strehl_uncertainty, the final Strehl's standard uncertainty "
                   "(null in records from version 1: not measured then)"),
}  # fmt: skip


def migrate(doc: dict) -> tuple[dict, list[str]]:
    """A state document of any version this aoctl knows, brought to STATE_VERSION, and a note per step;
    InputError for a version that is not a whole number, or newer than this aoctl's."""
    version = doc.get("version", 1)
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise InputError(f"state version {version!r} is not a version this aoctl wrote")
    if version > STATE_VERSION:
        raise InputError(f"state version {version} was written by a newer aoctl; this one reads up to {STATE_VERSION}")
    notes = []
    while version < STATE_VERSION:
        step, note = MIGRATIONS[version]
        doc = step(doc)
        notes.append(f"version {version} -> {version + 1}: {note}")
        version += 1
        doc["version"] = version
    return doc, notes


class ReferenceRecord(BaseModel):
    """A reference as saved; validated on reading as strictly as `reference.set` validates a request."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)

    time: float = Field(description="Unix time of the change")
    coefficients: Coefficients
    source: str = Field(description="set | reset | calibration | restore | start")
    note: str = ""
    client: str | None = Field(None, description="the client that asked for it, as status names clients")
    job: str | None = Field(None, description="the calibration job that made it")
    run_dir: str | None = Field(None, description="that calibration's run folder")
    iteration: int | None = Field(None, ge=0, description="that calibration's iteration whose reference it is")
    restored_from: float | None = Field(None, description="for a restore: the time of the record brought back")


class CalibrationRecord(BaseModel):
    """A calibration as saved; every number finite, as strictly checked as a request."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)

    time: float
    job: str
    run_dir: str
    initial_strehl: float
    strehl: list[float] = Field(description="estimated Strehl ratio per iteration")
    best_iteration: int
    reference: list[float]
    coefficients: list[list[float]] = Field(description="the estimate of each iteration, Noll, waves")
    final_strehl: float | None = Field(
        None, description="the reference left on the loop, measured afresh at the end (older records: absent)"
    )
    final_strehl_uncertainty: float | None = Field(
        None, ge=0, description="one standard deviation of final_strehl (older records, or unknown: absent)"
    )


class ShotRecord(BaseModel):
    """A shot the mirror was frozen for: when, for how long, who asked, the state it froze, how it ended."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)

    id: str = Field(description="the facility's shot id")
    time: float = Field(description="Unix time of the freeze")
    window_s: float
    client: str | None = None
    loop_running: bool = Field(description="the loop was closed when the shot froze it (it resumes after)")
    applied_v: list[float] | None = Field(description="the voltages held, V; null if the mirror's state was unknown")
    reference: list[float] = Field(description="the WFS reference then, Noll, waves")
    ended: float | None = Field(None, description="Unix time the freeze ended; null while it lasts")
    ended_by: str | None = Field(None, description="its window ended, shot.release, or mirror.safe")


class DaemonState(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    version: int = STATE_VERSION
    reference: ReferenceRecord = ReferenceRecord(time=0.0, coefficients=[], source="start")
    reference_history: list[ReferenceRecord] = []
    calibrations: list[CalibrationRecord] = []
    shots: list[ShotRecord] = []


class Matrices(BaseModel):
    model_config = ConfigDict(arbitrary_types_allowed=True)

    interaction: np.ndarray  # (2S, E) px / V
    control: np.ndarray  # (E, 2S) V / px
    noise: np.ndarray | None = None  # (2S, E) px / V, the interaction matrix's noise (older files: None)
    tiptilt: np.ndarray | None = None  # (2S, 2) px / urad, the tip/tilt mount's (None: no mount measured)
    modes_kept: int
    time: float


class StateStore:
    """Load once at start, then every change is saved before it is acknowledged."""

    def __init__(self, state_dir: str | Path, history_limit: int = 1000) -> None:
        self.dir = Path(state_dir).expanduser()
        self.history_limit = history_limit
        self._lock = threading.Lock()
        self.state = DaemonState()
        self.matrices: Matrices | None = None

    @property
    def state_file(self) -> Path:
        return self.dir / "state.json"

    @property
    def matrices_file(self) -> Path:
        return self.dir / "matrices.npz"

    def load(self) -> StateStore:
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise InputError(f"state directory {self.dir}: cannot create it ({e})") from None
        if self.state_file.exists():
            self.state = self._read_state()
        if self.matrices_file.exists():
            self.matrices = self._read_matrices()
        return self

    def _read_state(self) -> DaemonState:
        p = self.state_file
        try:
            doc = json.loads(p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(f"{p}: unreadable state ({e}); move it away to start without it") from None
        if not isinstance(doc, dict):
            raise InputError(f"{p}: invalid state (a JSON object expected); move it away")
        old = doc.get("version", 1)
        try:
            doc, notes = migrate(doc)
        except InputError as e:
            raise InputError(f"{p}: {e}; move it away to start without it") from None
        try:
            state = DaemonState.model_validate(doc)
        except ValidationError as e:
            raise InputError(f"{p}: invalid state ({describe_validation_error(e)}); move it away") from None
        if notes:
            kept = p.with_name(f"{p.name}.v{old}")
            if not kept.exists():
                shutil.copy2(p, kept)  # the file as the older aoctl wrote it, for going back to that version
            for note in notes:
                log.warning("%s: migrated, %s (the old file kept as %s)", p, note, kept.name)
        return state

    def _read_matrices(self) -> Matrices:
        p = self.matrices_file
        try:
            z = read_npz(p, "a matrices file")
            m = Matrices(
                interaction=z["interaction"].astype(float),
                control=z["control"].astype(float),
                modes_kept=int(z["modes_kept"]),
                time=float(z["time"]),
                noise=z["noise"].astype(float) if "noise" in z else None,
                tiptilt=z["tiptilt"].astype(float) if "tiptilt" in z else None,
            )
        except InputError as e:
            raise InputError(f"{e}; move it away and measure again") from None
        except Exception as e:  # noqa: BLE001 - any decoding failure is an unreadable file
            raise InputError(f"{p}: unreadable matrices ({e}); move it away and measure again") from None
        if m.interaction.ndim != 2 or m.control.shape != m.interaction.shape[::-1]:
            raise InputError(f"{p}: matrix shapes {m.interaction.shape} and {m.control.shape} do not match")
        if m.noise is not None and m.noise.shape != m.interaction.shape:
            raise InputError(f"{p}: noise matrix {m.noise.shape} does not match the interaction matrix")
        if m.tiptilt is not None and m.tiptilt.shape != (m.interaction.shape[0], 2):
            raise InputError(f"{p}: tip/tilt matrix {m.tiptilt.shape} does not match the interaction matrix")
        matrices = (("interaction", m.interaction), ("control", m.control), ("noise", m.noise), ("tiptilt", m.tiptilt))
        for name, matrix in matrices:
            if matrix is not None and not np.all(np.isfinite(matrix)):
                raise InputError(f"{p}: the {name} matrix holds non-finite values; move it away and measure again")
        return m

    # --- changes -----------------------------------------------------------------------
    def set_reference(self, coefficients, source: str, note: str = "", **provenance) -> ReferenceRecord:
        """Save a new reference; `provenance`: client, job, run_dir, iteration, restored_from."""
        record = ReferenceRecord(
            time=time.time(), coefficients=[float(c) for c in coefficients], source=source, note=note, **provenance
        )
        with self._lock:
            history = ([self.state.reference] if self.state.reference.source != "start" else []) + list(
                self.state.reference_history
            )
            self.state = self.state.model_copy(
                update={"reference": record, "reference_history": history[: self.history_limit]}
            )
            self._save_state()
        return record

    def add_calibration(self, record: CalibrationRecord) -> None:
        with self._lock:
            runs = [record, *self.state.calibrations][: self.history_limit]
            self.state = self.state.model_copy(update={"calibrations": runs})
            self._save_state()

    def add_shot(self, record: ShotRecord) -> None:
        with self._lock:
            shots = [record, *self.state.shots][: self.history_limit]
            self.state = self.state.model_copy(update={"shots": shots})
            self._save_state()

    def end_shot(self, shot_id: str, ended: float, by: str) -> None:
        """Mark the newest open record of `shot_id` ended."""
        with self._lock:
            shots = list(self.state.shots)
            for i, r in enumerate(shots):
                if r.id == shot_id and r.ended is None:
                    shots[i] = r.model_copy(update={"ended": ended, "ended_by": by})
                    break
            self.state = self.state.model_copy(update={"shots": shots})
            self._save_state()

    def set_matrices(
        self,
        interaction: np.ndarray,
        control: np.ndarray,
        modes_kept: int,
        noise: np.ndarray | None = None,
        tiptilt: np.ndarray | None = None,
    ) -> None:
        m = Matrices(
            interaction=interaction, control=control, modes_kept=modes_kept, time=time.time(), noise=noise,
            tiptilt=tiptilt,
        )  # fmt: skip

        def write(f) -> None:
            buf = io.BytesIO()
            extra = {name: a for name, a in (("noise", m.noise), ("tiptilt", m.tiptilt)) if a is not None}
            np.savez(buf, interaction=m.interaction, control=m.control, modes_kept=m.modes_kept, time=m.time, **extra)
            f.write(buf.getvalue())

        with self._lock:
            atomic_write(self.matrices_file, write)
            self.matrices = m

    def _save_state(self) -> None:
        data = self.state.model_dump_json(indent=1).encode()
        atomic_write(self.state_file, lambda f: f.write(data))
