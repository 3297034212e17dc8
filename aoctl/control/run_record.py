"""The recorder of a calibration run: its directory and every file in it, and the notes a person reads.

    RUN_ROOT/YYYYmmdd-HHMMSS/
        config.json              the whole configuration the run used
        registration.json        the focal camera against the mirror (register_focal)
        frames/NAME.npz          each diversity set as the models saw it (and as the camera took it)
        iterations.jsonl         one IterationResult per line, written as each ends
        result.json              the CalibrationResult, written once at the end
        ended.json               instead of result.json, for a run cancelled, failed or interrupted:
                                 how it ended and what it had done (RunEnding)

RUN_ROOT/registration.json keeps the last run's registration, so the next run can say what changed.
"""

from __future__ import annotations

import json
import logging
import re
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from aoctl.core.estimate import StrehlEstimate
from aoctl.core.files import atomic_write

from .calibration_result import Acquisition, CalibrationResult, IterationResult, RunEnding
from .registration import FocalRegistration

log = logging.getLogger("aoctl.calibration")


def new_run_dir(root: str | Path) -> Path:
    """A fresh directory under `root`, named by the UTC time (with -1, -2, ... if taken)."""
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    base = Path(root) / stamp
    path, n = base, 1
    while path.exists():
        path = base.with_name(f"{stamp}-{n}")
        n += 1
    path.mkdir(parents=True)
    return path


def write_config(run_dir: Path, config) -> None:
    atomic_write(
        run_dir / "config.json", lambda f: f.write(json.dumps(config.model_dump(mode="json"), indent=2).encode())
    )


class Notes:
    """What the run noticed and a person should know: logged as warnings and kept for result.json."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self._kinds: set[str] = set()

    def warn(self, line: str) -> None:
        log.warning("%s", line)
        self.lines.append(line)

    def warn_once(self, line: str) -> None:
        """A warning kept once per kind (the line with its numbers left out): the same thing seen again in
        a later iteration is logged at debug level only."""
        kind = re.sub(r"\d[\d.e+-]*", "#", line)
        if kind in self._kinds:
            log.debug("%s", line)
            return
        self._kinds.add(kind)
        self.warn(line)


class RunRecorder:
    """Writes one run's files (atomically, each as soon as it is known)."""

    def __init__(self, run_dir: str | Path, run_root: str | Path) -> None:
        self.run_dir, self.run_root = Path(run_dir), Path(run_root)

    def start(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)

    def frames(self, name: str, acq: Acquisition, diversity, strehl: StrehlEstimate | None = None) -> None:
        """frames/<name>.npz: the set's frames as the models saw them (and the camera's own, where mapped), the
        diversity, the exposures, the long exposure, and the in-focus plane's Strehl estimate and uncertainty
        (NaN: not measured or unknown), so that every client shows the calibration's own number for them."""
        path = self.run_dir / "frames" / f"{name}.npz"
        nan = float("nan")
        value = nan if strehl is None else strehl.value
        uncertainty = nan if strehl is None or strehl.uncertainty is None else strehl.uncertainty
        atomic_write(
            path,
            lambda f: np.savez_compressed(
                f,
                frames=acq.frames,
                **({} if acq.camera_frames is None else {"camera_frames": acq.camera_frames}),
                diversity=np.asarray(diversity),
                exposures_s=acq.exposures_s,
                **({} if acq.long_frames is None else {"long_frames": acq.long_frames}),
                long_exposure_s=np.nan if acq.long_exposure_s is None else acq.long_exposure_s,
                strehl=value,
                strehl_uncertainty=uncertainty,
            ),
        )

    def iteration(self, item: IterationResult) -> None:
        with (self.run_dir / "iterations.jsonl").open("a") as f:
            f.write(item.model_dump_json() + "\n")

    def result(self, result: CalibrationResult) -> None:
        atomic_write(self.run_dir / "result.json", lambda f: f.write(result.model_dump_json(indent=2).encode()))

    def ending(self, ending: RunEnding) -> None:
        atomic_write(self.run_dir / "ended.json", lambda f: f.write(ending.model_dump_json(indent=2).encode()))

    def previous_registration(self, notes: Notes) -> FocalRegistration | None:
        """The last run's registration (RUN_ROOT/registration.json), None if there is none or it is unreadable."""
        path = self.run_root / "registration.json"
        if not path.exists():
            return None
        try:
            return FocalRegistration.model_validate_json(path.read_bytes())
        except (OSError, ValueError) as e:
            notes.warn(f"{path}: unreadable ({str(e).splitlines()[0]}); measured afresh, not compared")
            return None

    def registration(self, reg: FocalRegistration) -> None:
        """This run's registration, in the run and as the one the next run compares with."""
        doc = reg.model_dump_json(indent=2).encode()
        for path in (self.run_dir / "registration.json", self.run_root / "registration.json"):
            atomic_write(path, lambda f: f.write(doc))
