"""Settings the calibration package owns: [reconstruction] and [dataset] of config.toml.

The application assembles them into its Config; this package reads them alone.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class _Settings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ReconstructionConfig(_Settings):
    """Defaults of `aoctl reconstruct` and of the calibration's reconstruction step."""

    modes: int = Field(25, ge=4, le=1000, description="Noll modes j = 1..modes (piston/tilt reported 0)")
    method: Literal["lbfgs", "nn", "hybrid"] = "lbfgs"
    objective: Literal["auto", "frames", "ncc"] = Field(
        "auto",
        description="frames: model the recorded frames (flux, background, position, masks, noise); "
        "ncc: the paper's NCC of preprocessed amplitudes; auto: frames for intensities, ncc for amplitudes",
    )
    init: Literal["zero", "random"] = "zero"
    starts: int = Field(1, ge=1, le=1000)
    shared_shift: bool = Field(True, description="one focal shift for all planes (False: the paper's per plane)")
    pupil_pixels: int | None = Field(None, ge=16, le=4096, description="model sampling; None: by mode count")
    method_fourier: Literal["mft", "fft"] = "mft"
    dtype: Literal["float32", "float64"] = "float32"
    device: str = "cpu"
    max_iter: int = Field(500, ge=1)
    seed: int = Field(0, ge=0)
    model: str | None = Field(None, description="nn/hybrid network: a shipped name or a .pt path; None: by modes")
    fallback_starts: int = Field(
        6, ge=0, le=100, description="hybrid: extra starts where the network's start fits poorly"
    )


class DatasetConfig(_Settings):
    """Defaults of `aoctl dataset generate` (the paper protocol)."""

    pupil_pixels: int = Field(512, ge=16, le=4096, description="finer than any reconstruction model")
    size: int = Field(128, ge=8, le=4096)
    pixel_scale: float = Field(0.25, gt=0, description="lambda F/D per pixel")
    diversity: tuple[float, ...] = (-0.5, 0.0, 0.5)
