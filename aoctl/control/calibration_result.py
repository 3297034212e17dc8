"""What a calibration run gives and keeps: each diversity set acquired, each reconstruction's estimate,
each iteration's numbers, the run's result (result.json) and, for a run that did not finish, how it
ended (ended.json), as typed values."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from aoctl.core.estimate import StrehlEstimate

from .diversity_check import DiversityCheck
from .orientation import OrientationCheck
from .registration import FocalRegistration
from .tiptilt import TipTiltSummary
from .unseen import UnseenVolts


@dataclass(frozen=True)
class FocalEstimate:
    """What the reconstruction of one diversity set gives the calibration."""

    coefficients: np.ndarray  # Noll, waves
    warnings: tuple[str, ...] = ()  # what the reconstruction noticed (masked pixels, poor matches, ...)
    shift_px: np.ndarray | None = None  # (K, 2) each plane's fitted spot position (rows, cols), pixels
    unexplained: tuple[float, ...] | None = None  # per plane, the signal's share the fit leaves (None: not known)


class IterationResult(BaseModel):
    model_config = ConfigDict(extra="forbid")

    iteration: int
    strehl: float = Field(description="estimated from the in-focus image, after this iteration's update")
    strehl_uncertainty: float | None = Field(None, description="one standard deviation of strehl (None: unknown)")
    residual_rms: float = Field(description="RMS (waves) of the focus wavefront estimated after the update")
    coefficients: list[float] = Field(description="that estimate, Noll, waves")
    reference: list[float] = Field(description="the reference after this iteration, Noll, waves")
    seconds: float
    true_strehl: float | None = None
    rejected: bool = Field(
        False, description="the update lowered the Strehl: the best reference was restored and measured again"
    )
    rejected_strehl: float | None = Field(None, description="where rejected: the Strehl the undone update gave")
    plane_shift_px: list[list[float]] | None = Field(
        None, description="each plane's fitted spot position (rows, cols) pixels from the frame's centre"
    )
    wander_px: float | None = Field(
        None, description="RMS distance (pixels) of single frames from their plane's mean position (beam wander)"
    )
    unseen: UnseenVolts | None = Field(
        None, description="the mirror's command on the modes the sensors do not see, with this iteration's reference"
    )
    unseen_room_strehl: float | None = Field(
        None,
        description="the Strehl share the update's plan bought by moving those modes at the safety limits "
        "(None: it held them at rest)",
    )
    pointing_cost_strehl: float | None = Field(
        None,
        description="the Strehl share holding the focal spot cost this update, as its plan predicts it: the plan "
        "with tip/tilt held against the same plan with them free (None: the pointing was not held)",
    )


class CalibrationResult(BaseModel):
    model_config = ConfigDict(extra="forbid")

    initial_strehl: float
    initial_strehl_uncertainty: float | None = Field(None, description="one standard deviation (None: unknown)")
    initial_true_strehl: float | None = None
    iterations: list[IterationResult]
    reference: list[float]
    best_iteration: int
    final_strehl: float | None = Field(
        None,
        description="the reference left on the loop (best_iteration's) measured once more after the last "
        "iteration: a fresh measurement, not the best of the noisy estimates that chose it",
    )
    final_strehl_uncertainty: float | None = Field(None, description="one standard deviation (None: unknown)")
    final_true_strehl: float | None = Field(None, description="simulated bench only: the true Strehl then")
    run_dir: str
    fitting_limit_strehl: float | None = Field(
        None,
        description="simulated bench only: the best Strehl of a least-squares mirror fit within the safety limits "
        "(holding the focal spot where it is when hold_pointing is set)",
    )
    fitting_limit_unlimited_strehl: float | None = Field(None, description="the same fit without the limits")
    fitting_limit_held_strehl: float | None = Field(
        None, description="simulated bench only: the fit within the safety limits with the focal spot held"
    )
    fitting_limit_free_strehl: float | None = Field(
        None, description="simulated bench only: the fit within the safety limits with the focal spot free to move"
    )
    tiptilt: TipTiltSummary | None = Field(
        None, description="the tip/tilt mount that held the pointing, where the lab has one ([tiptilt])"
    )
    truth_available: bool = Field(
        False,
        description="whether the devices offered a truth (drivers.truth: a simulator): without it, true_strehl "
        "and the fitting limits are absent because nothing can know them, not because they were lost",
    )
    registration: FocalRegistration | None = Field(
        None, description="the focal camera against the mirror, as measured at the start (register_focal)"
    )
    diversity_check: DiversityCheck | None = Field(
        None, description="the diversity the focal camera saw at the start, measured from its planes"
    )
    orientation_check: OrientationCheck | None = Field(
        None,
        description="how the focal reconstruction's changes mapped onto the updates that made them: a camera "
        "mirrored or turned against the WFS shows there (orientation.check_orientation)",
    )
    unseen_initial: UnseenVolts | None = Field(
        None, description="the mirror's command on the modes the sensors do not see, at the start (unseen.py)"
    )
    warnings: list[str] = Field(default_factory=list, description="what the run noticed and a person should know")

    def best_measured(self) -> tuple[StrehlEstimate, float | None]:
        """The Strehl, estimated and true, that best_iteration measured (what chose it)."""
        if self.best_iteration == 0:
            return StrehlEstimate(value=self.initial_strehl, uncertainty=self.initial_strehl_uncertainty), (
                self.initial_true_strehl
            )
        best = next(i for i in self.iterations if i.iteration == self.best_iteration)
        return StrehlEstimate(value=best.strehl, uncertainty=best.strehl_uncertainty), best.true_strehl

    def left_on_loop(self) -> tuple[StrehlEstimate, float | None]:
        """The Strehl, estimated and true, of the reference the run left on the loop: its final measurement
        (a run made before there was one: what its best iteration measured)."""
        if self.final_strehl is not None:
            return StrehlEstimate(value=self.final_strehl, uncertainty=self.final_strehl_uncertainty), (
                self.final_true_strehl
            )
        return self.best_measured()


class RunEnding(BaseModel):
    """How a run that wrote no result.json ended (ended.json): cancelled, failed or interrupted, where, and
    what it had done by then."""

    model_config = ConfigDict(extra="forbid")

    state: Literal["cancelled", "failed", "interrupted"] = Field(
        description="cancelled: a cancel asked of it; interrupted: Ctrl-C or a signal; failed: an error"
    )
    message: str = Field(description="the error or the reason, one line")
    phase: str = Field(description="what the run was doing: start, iteration k, final measurement, ...")
    time: float = Field(description="Unix time of the end")
    reference_restored: bool = Field(description="whether the reference from before the run is back on the loop")
    done: CalibrationResult | None = Field(
        None,
        description="what it had done, as a result whose reference is the restored one (iteration 0); "
        "None when it ended before its first measurement",
    )


class Acquisition(BaseModel):
    """One set of planes: averaged frames (K, H, W) in ADU and the individual ones, in the models' frame."""

    model_config = ConfigDict(arbitrary_types_allowed=True)

    frames: np.ndarray  # (K, M, H, W) as the models see them (canonical, the models' shape with register_focal)
    averaged: np.ndarray  # (K, H, W) each plane's frames moved onto their mean position and averaged
    wander_px: np.ndarray  # (K, M, 2) each frame's centroid from its plane's mean, (rows, cols) pixels
    camera_frames: np.ndarray | None = None  # (K, M, H', W') as the camera took them, where they differ
    backgrounds: np.ndarray  # (K,) ADU, per plane
    exposures_s: np.ndarray  # (K,) the focal exposure of each plane
    long_frames: np.ndarray | None = None  # (M, H, W) the in-focus plane at long_exposure_s
    long_exposure_s: float | None = None
    true_strehl: float | None = None  # the truth's (a simulator), while the in-focus frames were taken
    wfs_defocus: np.ndarray | None = None  # (K,) Noll 4 (waves) the WFS measured with the loop on each plane
