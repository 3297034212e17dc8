"""Settings the calibration package owns.

`ReconstructionSettings` is config.toml [reconstruction]: what a lab chooses once.
`ReconstructionOptions` adds the options of a single `aoctl reconstruct` run (flags only: starts,
sampling, precision, iteration limits), with their defaults here.  `DatasetOptions` holds the
defaults of `aoctl dataset generate` (flags only).  The application assembles the first into
its Config; this package reads them alone.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class _Settings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ReconstructionSettings(_Settings):
    """config.toml [reconstruction]: the reconstruction of `aoctl reconstruct` and of each calibration step."""

    modes: int = Field(25, ge=4, le=1000, description="Noll modes j = 1..modes reconstructed (piston, tilt: 0)")
    method: Literal["auto", "lbfgs", "nn", "hybrid", "misell"] = Field(
        "auto",
        description="auto: hybrid where a network serves the mode count (model, or a shipped one), else misell; "
        "lbfgs: one L-BFGS start; nn: the network alone; hybrid: the network's start, then L-BFGS, then Misell "
        "and scattered starts where the fit is poor; misell: the same stages from zero, no network",
    )
    objective: Literal["auto", "frames", "ncc"] = Field(
        "auto",
        description="frames: model the recorded frames (flux, background, position, masks, noise); "
        "ncc: the paper's NCC of preprocessed amplitudes; auto: frames for intensities, ncc for amplitudes",
    )
    model: str | None = Field(None, description="nn/hybrid network: a shipped name or a .pt path; None: by modes")
    fallback_starts: int = Field(
        6, ge=0, le=100, description="hybrid: extra starts where the network's start fits poorly"
    )
    device: str = Field("cpu", description="torch device of the reconstruction: cpu, cuda or cuda:N")


class ReconstructionOptions(ReconstructionSettings):
    """[reconstruction] and the options of one run (command-line flags of `aoctl reconstruct`)."""

    init: Literal["zero", "random"] = Field("zero", description="first start: zero, or drawn from the protocol")
    starts: int = Field(1, ge=1, le=1000, description="L-BFGS starts; the best objective is kept")
    shared_shift: bool = Field(
        False, description="one pointing for all planes (False: each plane its own sub-pixel pointing)"
    )
    pupil_pixels: int | None = Field(None, ge=16, le=4096, description="model sampling; None: by mode count")
    method_fourier: Literal["mft", "fft"] = Field("mft", description="matrix Fourier transform or padded FFT")
    dtype: Literal["float32", "float64"] = Field("float32", description="precision of the model")
    max_iter: int = Field(500, ge=1, description="L-BFGS iterations per start")
    seed: int = Field(0, ge=0, description="seed of the random starts")

    def resolved_method(self) -> str:
        """The method a run uses: `auto` is the hybrid where a network serves the mode count (`model`, or a
        shipped one), else misell (the same stages from zero): on the paper's protocol one L-BFGS start from
        zero alone ends in wrong minima."""
        if self.method != "auto":
            return self.method
        from .network import shipped_model

        return "hybrid" if self.model is not None or shipped_model(self.modes) is not None else "misell"

    @classmethod
    def of(cls, settings: ReconstructionSettings, **options) -> ReconstructionOptions:
        """The run's full options: `settings` and the given options (the rest at their defaults)."""
        return cls.model_validate({**settings.model_dump(), **options})


class DatasetOptions(_Settings):
    """Defaults of `aoctl dataset generate` (the paper protocol)."""

    pupil_pixels: int = Field(512, ge=16, le=4096, description="pupil samples across; finer than any model")
    size: int = Field(128, ge=8, le=4096, description="focal images are size x size pixels")
    pixel_scale: float = Field(0.25, gt=0, description="lambda F/D per pixel")
    diversity: tuple[float, ...] = Field((-0.5, 0.0, 0.5), description="waves of Noll Z_4 on each plane")
