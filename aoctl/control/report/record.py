"""A calibration run read back from its directory: the result, the settings it ran with, the focus panels."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from aoctl.core.errors import InputError, describe_validation_error
from aoctl.core.files import read_npz
from aoctl.core.optics.imaging import PhaseDiversityModel
from calibration.preprocess import background_level

from ..calibration_result import CalibrationResult, RunEnding
from ..calibration_settings import CalibrationSettings
from ..frame_stack import BORDER_PX


@dataclass
class FocusPanel:
    """One in-focus acquisition: its frames averaged, background off, normalised to unit flux."""

    label: str
    image: np.ndarray  # (H, W), sums to 1
    strehl: float | None  # as the run estimated it (None where the run did not record it)


@dataclass
class RunRecord:
    run_dir: Path
    result: CalibrationResult | None  # None: the run ended before its first measurement (see `ending`)
    settings: CalibrationSettings
    panels: list[FocusPanel]
    diffraction_limited: np.ndarray  # (H, W) at the models' pixel scale, sums to 1
    missing: list[str] = field(default_factory=list)  # frame files the run should have written and did not
    ending: RunEnding | None = None  # a run that did not finish: how it ended (ended.json)

    @property
    def pixel_scale(self) -> float:
        """lambda F/D per pixel of the panels."""
        return self.settings.pixel_scale


def _json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: not found (is this a calibration run directory?)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: not readable as JSON ({e})") from None


def _settings(run_dir: Path) -> CalibrationSettings:
    raw = _json(run_dir / "config.json").get("calibration", {})
    try:
        return CalibrationSettings.model_validate(raw)
    except ValidationError as e:
        raise InputError(f"{run_dir / 'config.json'}: calibration.{describe_validation_error(e)}") from None


def recorded_strehl(path: Path) -> tuple[float | None, float | None]:
    """The Strehl estimate and uncertainty the calibration recorded with one frames/*.npz (None: not recorded,
    or unknown)."""
    z = read_npz(path, "a frames file of a calibration run")

    def number(key: str) -> float | None:
        if key not in z or z[key].shape != ():
            return None
        x = float(z[key])
        return x if np.isfinite(x) else None

    return number("strehl"), number("strehl_uncertainty")


def focus_image(path: Path) -> np.ndarray:
    """The in-focus plane of one frames/*.npz, averaged, background off, unit flux."""
    z = read_npz(path, "a frames file of a calibration run")
    if "frames" not in z or "diversity" not in z:
        raise InputError(f"{path}: not a frames file of a calibration run (no 'frames' and 'diversity' arrays)")
    frames, diversity = z["frames"], z["diversity"]
    plane = frames[int(np.argmin(np.abs(diversity)))].astype(float)
    image = plane.mean(axis=0) - background_level(plane, BORDER_PX)
    total = image.sum()
    if not np.isfinite(total) or total <= 0:
        raise InputError(f"{path}: the in-focus frames hold no light above the background")
    return image / total


def read_run(run_dir: str | Path) -> RunRecord:
    """The run in `run_dir`; a file missing or not what a run writes is a one-line InputError."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: not a directory")
    ending = None
    finished = (run_dir / "result.json").exists()
    if not finished and (run_dir / "ended.json").exists():
        try:
            ending = RunEnding.model_validate(_json(run_dir / "ended.json"))
        except ValidationError as e:
            raise InputError(f"{run_dir / 'ended.json'}: {describe_validation_error(e)}") from None
        result = ending.done
    elif not finished and (run_dir / "config.json").exists():
        raise InputError(
            f"{run_dir}: the run wrote no result.json and no ended.json: it was killed (or is still running)"
        )
    else:
        raw = _json(run_dir / "result.json")
        try:
            result = CalibrationResult.model_validate(raw)
        except ValidationError as e:
            raise InputError(f"{run_dir / 'result.json'}: {describe_validation_error(e)}") from None
    settings = _settings(run_dir)
    frames, panels, missing = run_dir / "frames", [], []
    if result is None:
        return RunRecord(run_dir, None, settings, [], _diffraction_limited((128, 128), settings), [], ending)

    def panel(name: str, label: str, strehl: float | None) -> None:
        path = frames / f"{name}.npz"
        if path.exists():
            panels.append(FocusPanel(label, focus_image(path), strehl))
        else:
            missing.append(path.name)

    panel("iteration_00", "start", result.initial_strehl)
    for item in result.iterations:
        k = item.iteration
        if item.rejected:
            panel(f"iteration_{k:02d}", f"iteration {k}, rejected", item.rejected_strehl)
            panel(f"iteration_{k:02d}_rejected_retry", f"iteration {k}, best again", item.strehl)
        else:
            panel(f"iteration_{k:02d}", f"iteration {k}", item.strehl)
    if result.final_strehl is not None:
        panel("final", f"final: iteration {result.best_iteration}'s reference", result.final_strehl)
    shape = panels[0].image.shape if panels else (128, 128)
    return RunRecord(run_dir, result, settings, panels, _diffraction_limited(shape, settings), missing, ending)


def _diffraction_limited(shape: tuple[int, int], settings: CalibrationSettings) -> np.ndarray:
    """(H, W) the unaberrated focus at the run's pixel scale, unit flux."""
    dl = PhaseDiversityModel(4, 128, shape, settings.pixel_scale).intensity(np.zeros((1, 4)), [0.0])[0, 0]
    dl = dl.double().numpy()
    return dl / dl.sum()
