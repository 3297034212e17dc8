"""Settings of `aoctl train` (a TOML file plus flags), saved in the run directory."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from aoctl.core.config_file import read_toml
from aoctl.core.errors import InputError, describe_validation_error

from ..unet import UNetSpec

NETWORK_DIVERSITY = (-0.5, 0.0)  # the two planes the network takes (Rodimkov et al. sec. 3.2)


class DataSettings(BaseModel):
    """The synthetic training data (Rodimkov et al. sec. 3.1 protocol)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    modes: int = Field(25, ge=4, le=1000)
    pixel_scale: float = Field(0.25, gt=0, description="lambda F/D per pixel")
    pupil_pixels: int = Field(256, ge=16, le=4096, description="sampling the images are rendered at")
    diversity: tuple[float, ...] = NETWORK_DIVERSITY


class BufferSettings(BaseModel):
    """The circular buffer of Rodimkov et al. sec. 3.2.2 and its generator processes."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    capacity: int = Field(8192, ge=1, description="samples; pre-filled before training")
    chunk: int = Field(32, ge=1, description="samples a generator writes at once")
    producers: int = Field(1, ge=1, le=256, description="generator processes")
    refresh_chunks_per_step: float = Field(0.5, ge=0, description="new chunks inserted per optimiser step")
    threads_per_producer: int = Field(1, ge=1)

    @model_validator(mode="after")
    def _check(self) -> BufferSettings:
        if self.capacity % self.chunk:
            raise ValueError(f"capacity {self.capacity} must be a multiple of chunk {self.chunk}")
        return self

    @property
    def chunks(self) -> int:
        return self.capacity // self.chunk


class TrainingSettings(BaseModel):
    """Everything that decides a training run; the same settings and seed give the same weights."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    network: UNetSpec = UNetSpec(base_channels=8)
    data: DataSettings = DataSettings()
    buffer: BufferSettings = BufferSettings()
    steps: int = Field(20000, ge=1)
    batch_size: int = Field(32, ge=1)
    learning_rate: float = Field(5e-4, gt=0, description="Adam's step size (the first, for a schedule)")
    schedule: Literal["constant", "cosine"] = Field(
        "constant", description="cosine: from learning_rate down to final_learning_rate at `steps`"
    )
    final_learning_rate: float = Field(0.0, ge=0, description="the cosine schedule's last step size")
    augment: bool = True
    seed: int = Field(0, ge=0)
    validation_seed: int = Field(1_000_003, ge=0, description="separate from seed, so validation is never trained on")
    validation_count: int = Field(256, ge=1)
    validate_every: int = Field(500, ge=1, description="steps")
    checkpoint_every: int = Field(200, ge=1, description="steps")
    device: Literal["cpu", "cuda"] = "cpu"
    threads: int | None = Field(None, ge=1, description="torch threads of the trainer; None: torch's default")
    channels_last: bool = Field(True, description="faster convolutions on CPU")
    init_weights: str | None = Field(
        None, description="start from this model.pt or checkpoint.pt (fine-tuning); used at step 0 only"
    )
    prior_samples: int = Field(0, ge=0, description="samples the initial weights had already seen (for the card)")
    prior_seconds: float = Field(0.0, ge=0, description="wall time behind the initial weights (for the card)")

    @model_validator(mode="after")
    def _check(self) -> TrainingSettings:
        if self.validation_seed == self.seed:
            raise ValueError("validation_seed must differ from seed")
        if self.schedule == "cosine" and self.final_learning_rate > self.learning_rate:
            raise ValueError("final_learning_rate must not exceed learning_rate")
        if self.data.diversity != NETWORK_DIVERSITY:
            raise ValueError(f"the network takes the planes {NETWORK_DIVERSITY}; got {self.data.diversity}")
        return self


def load_settings(path: str | Path) -> TrainingSettings:
    """Settings from a TOML file; one-line InputError on any problem."""
    return validate_settings(read_toml(path, "training settings file"), str(path))


def validate_settings(raw: dict, where: str = "settings") -> TrainingSettings:
    try:
        return TrainingSettings.model_validate(raw)
    except ValidationError as e:
        raise InputError(f"{where}: {describe_validation_error(e)}") from None


def to_toml(settings: TrainingSettings) -> str:
    """The settings as TOML (tables for the nested models, None values left out)."""

    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    data = settings.model_dump(mode="json")
    top = [f"{k} = {value(v)}" for k, v in data.items() if not isinstance(v, dict) and v is not None]
    tables = [
        f"\n[{k}]\n" + "\n".join(f"{kk} = {value(vv)}" for kk, vv in v.items() if vv is not None)
        for k, v in data.items()
        if isinstance(v, dict)
    ]
    return "\n".join(top) + "\n" + "\n".join(tables) + "\n"
