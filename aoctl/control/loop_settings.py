"""config.toml [loop]: the closed loop's settings."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class LoopSettings(BaseModel):
    """config.toml [loop]."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    gain: float = Field(0.5, gt=0, le=1.0, description="integrator gain per step")
    leak: float = Field(0.0, ge=0, lt=1, description="integrator leak per step")
    poke_v: float = Field(20.0, gt=0, description="push-pull amplitude of the interaction matrix, volts")
    poke_averages: int = Field(1, ge=1, le=100, description="WFS frames averaged per poke")
    modal_pokes: bool = Field(
        True,
        description="after the zonal pokes, poke each mirror mode of their SVD again, as a mode, the weak ones far "
        "harder than one electrode at a time can (aoctl/control/interaction.py): modes the zonal pokes leave within "
        "their noise are measured and kept",
    )
    modes_kept: int | None = Field(None, ge=1, description="truncated SVD: modes kept (None: by threshold)")
    svd_threshold: float = Field(0.01, ge=0, lt=1, description="drop singular values below this share of the largest")
    control: Literal["zonal", "modal"] = Field(
        "zonal",
        description="zonal: truncated SVD of the interaction matrix on all slopes; modal: Noll modes 2..modal_modes "
        "of the slopes (fitted with DM_FIT_MODES) driven through the DM-to-Zernike matrix",
    )
    modal_modes: int = Field(25, ge=3, le=200, description="modal control: the Noll modes the loop corrects")
    reference_modes: int = Field(
        45,
        ge=4,
        le=200,
        description="Noll modes the loop's reference holds: more than the calibration corrects, so that a reference "
        "moved by what the mirror makes (its finer shapes too) is one the loop can reach; a calibration of more "
        "modes needs more (45 for 25: docs/decisions.md)",
    )
    converge_rms_px: float = Field(
        0.01, gt=0, description="converged when the RMS slope error (px) is below this, or stops changing"
    )
    max_steps: int = Field(60, ge=1, description="steps to wait for convergence")
