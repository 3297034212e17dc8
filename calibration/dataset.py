"""The phase-diversity file format, its validation, and reading recorded frames.

An .npz holds:
- `images`: (K, H, W) or (S, K, H, W), K diversity planes of S samples;
- `diversity`: (K,) waves of Noll Z_4 added on each plane;
- `pixel_scale`: lambda F/D per focal pixel;
- `kind` (optional): "intensity" (default, what a camera records) or "amplitude" (|E|);
- `coefficients` (optional): (S, N) true Noll coefficients in waves, index 0 = j=1;
- `saturation` (optional): the camera's saturation level, in the units of `images`;
- `gain` (optional): the camera's gain in electrons per ADU, and `read_noise` (optional,
  with `gain`): its read noise in electrons; without them the noise is measured in the frames;
- `metadata` (optional): a JSON string describing how the file was made.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from aoctl.core.errors import InputError, describe_validation_error
from aoctl.core.files import atomic_write, read_image, read_npz

from .preprocess import intensity_to_amplitude, normalise_amplitude

Kind = Literal["intensity", "amplitude"]
MIN_SIDE = 8


class PhaseDiversitySet(BaseModel):
    """Validated phase-diversity data: S samples of K planes of H x W pixels."""

    model_config = ConfigDict(arbitrary_types_allowed=True, frozen=True, extra="forbid")

    images: np.ndarray
    diversity: np.ndarray
    pixel_scale: float = Field(gt=0, allow_inf_nan=False)
    kind: Kind = "intensity"
    coefficients: np.ndarray | None = None
    saturation: float | None = Field(None, gt=0, allow_inf_nan=False)
    gain: float | None = Field(None, gt=0, allow_inf_nan=False, description="electrons per ADU")
    read_noise: float | None = Field(None, ge=0, allow_inf_nan=False, description="electrons")
    metadata: dict[str, Any] = Field(default_factory=dict)

    @field_validator("images", mode="before")
    @classmethod
    def _images(cls, v: Any) -> np.ndarray:
        a = np.asarray(v)
        if a.dtype.kind not in "uif":
            raise ValueError(f"images must be numeric, got dtype {a.dtype}")
        if a.ndim == 3:
            a = a[None]
        if a.ndim != 4:
            raise ValueError(f"images must be (K, H, W) or (S, K, H, W), got shape {a.shape}")
        if a.size == 0:
            raise ValueError(f"images are empty (shape {a.shape})")
        if min(a.shape[-2:]) < MIN_SIDE:
            raise ValueError(f"images of {a.shape[-2]} x {a.shape[-1]} pixels are too small (min {MIN_SIDE})")
        if not np.all(np.isfinite(a)):
            raise ValueError("images hold NaN or inf")
        return a

    @field_validator("diversity", mode="before")
    @classmethod
    def _diversity(cls, v: Any) -> np.ndarray:
        d = np.asarray(v, dtype=float)
        if d.ndim > 1:
            raise ValueError(f"diversity must be a 1-D list of waves, got shape {d.shape}")
        d = d.reshape(-1)
        if d.size == 0 or not np.all(np.isfinite(d)):
            raise ValueError("diversity must be a non-empty list of finite values (waves of Z_4)")
        return d

    @field_validator("coefficients", mode="before")
    @classmethod
    def _coefficients(cls, v: Any) -> np.ndarray | None:
        if v is None:
            return None
        c = np.asarray(v, dtype=float)
        if c.ndim == 1:
            c = c[None]
        if c.ndim != 2 or not np.all(np.isfinite(c)):
            raise ValueError("coefficients must be a finite (S, N) array")
        return c

    @model_validator(mode="after")
    def _consistent(self) -> PhaseDiversitySet:
        s, k = self.images.shape[:2]
        if self.diversity.size != k:
            raise ValueError(f"{self.diversity.size} diversity values for {k} planes")
        if self.coefficients is not None and self.coefficients.shape[0] != s:
            raise ValueError(f"{self.coefficients.shape[0]} coefficient rows for {s} samples")
        if (self.gain is None) != (self.read_noise is None):
            raise ValueError("gain and read_noise come together (electrons per ADU, electrons)")
        return self

    @property
    def n_samples(self) -> int:
        return self.images.shape[0]

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.images.shape[-2:])

    def check_frames(self, refuse_saturated: bool = True) -> None:
        """Refuse all-zero and flat frames, and saturated ones unless asked not to, naming
        the sample and plane that failed (the frame objective masks saturated pixels)."""
        full = self.saturation
        if full is None and self.images.dtype.kind == "u":
            full = float(np.iinfo(self.images.dtype).max)
        for s, sample in enumerate(self.images):
            for k, frame in enumerate(sample):
                where = f"sample {s}, plane {k} (diversity {self.diversity[k]:+g})"
                peak = frame.max()
                if not peak > frame.min():
                    raise InputError(f"{where} is flat (every pixel {peak:g}): no spot recorded")
                if refuse_saturated and full is not None and self.kind == "intensity":
                    n_sat = int(np.count_nonzero(frame >= full))
                    if n_sat:
                        raise InputError(f"{where} is saturated: {n_sat} pixels at or above {full:g}")

    def amplitudes(self, refuse_saturated: bool = True) -> np.ndarray:
        """Normalised field amplitudes (S, K, H, W): intensity frames are preprocessed first
        (the paper's path: background, clip, centring, square root; see preprocess.py)."""
        self.check_frames(refuse_saturated)
        out = np.empty(self.images.shape, dtype=float)
        for s, sample in enumerate(self.images):
            for k, frame in enumerate(sample):
                where = f"sample {s}, plane {k}"
                if self.kind == "intensity":
                    out[s, k] = intensity_to_amplitude(frame, where=where)
                else:
                    out[s, k] = normalise_amplitude(frame, where=where)
        return out


def _validated(**fields: Any) -> PhaseDiversitySet:
    try:
        return PhaseDiversitySet(**fields)
    except ValidationError as e:
        raise InputError(describe_validation_error(e)) from None


def load_npz(path: str | os.PathLike) -> PhaseDiversitySet:
    """Read and validate a phase-diversity .npz (see the module docstring)."""
    p = Path(path)
    data = read_npz(p, "a phase-diversity .npz")
    missing = [k for k in ("images", "diversity", "pixel_scale") if k not in data]
    if missing:
        raise InputError(f"{p}: missing key(s) {', '.join(missing)}")
    fields: dict[str, Any] = {"images": data["images"], "diversity": data["diversity"]}
    try:
        fields["pixel_scale"] = float(np.asarray(data["pixel_scale"]).reshape(()))
        if "kind" in data:
            fields["kind"] = str(np.asarray(data["kind"]).reshape(()))
        for key in ("saturation", "gain", "read_noise"):
            if key in data:
                fields[key] = float(np.asarray(data[key]).reshape(()))
        if "metadata" in data:
            fields["metadata"] = json.loads(str(np.asarray(data["metadata"]).reshape(())))
    except (ValueError, TypeError) as e:
        raise InputError(
            f"{p}: pixel_scale, kind, saturation, gain, read_noise and metadata must be scalars ({e})"
        ) from None
    if "coefficients" in data:
        fields["coefficients"] = data["coefficients"]
    return _validated(**fields)


def save_npz(path: str | os.PathLike, data: PhaseDiversitySet) -> Path:
    """Write atomically (temporary file in the same folder, fsync, rename)."""
    p = Path(path)
    if p.suffix != ".npz":
        raise InputError(f"{p}: the output file must end in .npz")
    p.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, Any] = {
        "images": data.images,
        "diversity": data.diversity,
        "pixel_scale": np.float64(data.pixel_scale),
        "kind": np.str_(data.kind),
        "metadata": np.str_(json.dumps(data.metadata)),
    }
    if data.coefficients is not None:
        arrays["coefficients"] = data.coefficients
    for key in ("saturation", "gain", "read_noise"):
        if getattr(data, key) is not None:
            arrays[key] = np.float64(getattr(data, key))
    return atomic_write(p, lambda f: np.savez(f, **arrays))


def from_image_files(
    paths: list[str | os.PathLike], diversity: list[float], pixel_scale: float, kind: Kind = "intensity"
) -> PhaseDiversitySet:
    """One sample from K image files, one per diversity plane, in the same order."""
    if len(paths) != len(diversity):
        raise InputError(f"{len(paths)} image files for {len(diversity)} diversity values")
    frames = [read_image(p) for p in paths]
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise InputError(f"image files differ in size: {sorted(shapes)}")
    dtypes = {f.dtype for f in frames}
    stack = np.stack(frames) if len(dtypes) == 1 else np.stack([f.astype(float) for f in frames])
    return _validated(images=stack, diversity=diversity, pixel_scale=pixel_scale, kind=kind)
