"""config.toml [calibration]: the settings of the NCPA calibration, apart from its code (no torch here),
so that reading a configuration costs what pydantic costs."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class CalibrationSettings(BaseModel):
    """config.toml [calibration]."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    iterations: int = Field(9, ge=1, le=100, description="reference updates")
    modes: int = Field(25, ge=4, le=200, description="Noll modes reconstructed and corrected (what the DM corrects)")
    gain: float = Field(1.0, gt=0, le=1.5, description="reference update = -gain x estimate")
    later_gain: float | None = Field(
        None, gt=0, le=1.5, description="gain from iteration 2 on (None: gain); lower damps estimation noise"
    )
    diversity: tuple[float, ...] = Field((-0.5, 0.0, 0.5), description="waves of Z_4 the mirror adds per plane")
    frames_per_plane: int = Field(4, ge=1, le=1000, description="focal frames averaged per plane")
    stop_when_converged: bool = Field(
        False, description="stop once the Strehl changes by under 0.002 between iterations"
    )
    reject_worse: float | None = Field(
        0.01,
        ge=0,
        description="an update whose Strehl falls this far below the best is undone (None: keep every update)",
    )
    run_root: str = Field("runs/calibration", description="run directories are made under this")
    pixel_scale: float = Field(
        0.25,
        gt=0,
        description="the models' focal pixel, lambda F/D; with register_focal the camera's own is measured and "
        "its frames resampled to this",
    )
    register_focal: bool = Field(
        True,
        description="measure the focal camera's flip, rotation, pixel scale and spot position through the loop "
        "(tip/tilt probes) before the first iteration, and reconstruct on frames mapped into the mirror's frame; "
        "false: the frames are taken as they are (aligned, at pixel_scale, 128 x 128)",
    )
    method: Literal["hybrid", "lbfgs"] = Field("hybrid", description="the reconstruction of each iteration")
    realisable_update: bool = Field(
        True, description="move the reference only by what the mirror can make within its limits"
    )
    hold_pointing: bool = Field(
        True,
        description="keep the focal spot where it was (the reference's tip/tilt stays); False lets the tip/tilt "
        "the mirror makes along with a correction move it, for a higher Strehl where the mirror is at its limits",
    )
    pointing_budget_lambda_d: float = Field(
        0.25,
        ge=0.0,
        le=5.0,
        description="with hold_pointing, how far (lambda/D) the focal spot's commanded position may move from where "
        "it was at the start, only where holding it exactly would cost Strehl (a mirror whose tilt comes with "
        "its coma); 0: held exactly",
    )
    auto_exposure: bool = Field(
        True, description="set the focal exposure per plane so its peak sits near 60 % of full scale"
    )
    min_exposure_s: float = Field(1e-5, gt=0, description="auto-exposure's shortest focal exposure, s")
    max_exposure_s: float = Field(1.0, gt=0, le=60, description="auto-exposure's longest focal exposure, s")
