"""Synthetic phase-diversity data for the paper's protocol (docs/method.md), reproducible by seed.

Images are computed on a finer pupil grid (512 pixels by default) than the reconstruction
model uses, so no method is tested only on its own discretisation.  Without a camera the
output is the paper's: field amplitudes, each normalised by its maximum, optionally
augmented (Rodimkov et al. sec. 3.2.1).  With a camera model the output is intensity frames in ADU.
"""

from __future__ import annotations

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from aoctl.core.optics.camera import CameraModel
from aoctl.core.optics.imaging import PhaseDiversityModel
from aoctl.core.optics.pupil import PupilSpec
from aoctl.core.progress import StepCallback, silent

from .augment import augment
from .dataset import PhaseDiversitySet
from .protocol import sample_coefficients

PAPER_DIVERSITY = (-0.5, 0.0, 0.5)


class SyntheticSpec(BaseModel):
    """How a synthetic set is made; stored in the file's metadata."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    n_modes: int = Field(25, ge=4, le=1000)
    count: int = Field(1000, ge=1)
    seed: int = Field(0, ge=0)
    diversity: tuple[float, ...] = PAPER_DIVERSITY
    pixel_scale: float = Field(0.25, gt=0)
    size: int = Field(128, ge=8, le=4096)
    pupil_pixels: int = Field(512, ge=16, le=4096)
    augment_strength: float | None = Field(None, ge=0, le=1)
    camera: CameraModel | None = None


def _streams(seed: int) -> tuple[np.random.Generator, np.random.SeedSequence]:
    root = np.random.SeedSequence(seed)
    coeff_seq, noise_seq = root.spawn(2)
    return np.random.default_rng(coeff_seq), noise_seq


def _model(spec: SyntheticSpec) -> PhaseDiversityModel:
    return PhaseDiversityModel(
        spec.n_modes,
        PupilSpec(n_pixels=spec.pupil_pixels),
        (spec.size, spec.size),
        spec.pixel_scale,
        dtype=torch.float64,
    )


class Renderer:
    """Field amplitudes of a spec's geometry for any coefficients; builds the model once."""

    def __init__(self, spec: SyntheticSpec) -> None:
        self.spec = spec
        self.model = _model(spec)
        self.factor = self.model.diversity_factor(spec.diversity)

    def chunks(self, coefficients: np.ndarray, chunk: int = 8):
        """(start, |E| of coefficients[start : start + chunk]) in float64, unnormalised."""
        c = np.asarray(coefficients, float)
        for start in range(0, c.shape[0], chunk):
            with torch.no_grad():
                yield start, self.model.amplitude(torch.as_tensor(c[start : start + chunk]), self.factor)

    def __call__(self, coefficients: np.ndarray, chunk: int = 8) -> np.ndarray:
        """Noiseless amplitudes (S, K, H, W) float32, each image normalised by its maximum."""
        c = np.asarray(coefficients, float)
        k, n = len(self.spec.diversity), self.spec.size
        out = np.empty((c.shape[0], k, n, n), dtype=np.float32)
        for start, amp in self.chunks(c, chunk):
            out[start : start + len(amp)] = _normalised(amp).numpy()
        return out


def _normalised(amplitudes: torch.Tensor) -> torch.Tensor:
    """Each image (..., H, W) divided by its maximum."""
    return amplitudes / amplitudes.flatten(-2).max(dim=-1).values[..., None, None]


def render(spec: SyntheticSpec, coefficients: np.ndarray, chunk: int = 8) -> np.ndarray:
    """Noiseless field amplitudes (S, K, H, W) of given coefficients, each normalised by its maximum."""
    return Renderer(spec)(coefficients, chunk)


def generate(spec: SyntheticSpec, chunk: int = 8, step_progress: StepCallback = silent) -> PhaseDiversitySet:
    """Make the set; the result does not depend on `chunk` (per-sample noise streams)."""
    coeff_rng, noise_seq = _streams(spec.seed)
    coefficients = sample_coefficients(spec.n_modes, spec.count, coeff_rng)
    k = len(spec.diversity)
    out_dtype = np.float32 if spec.camera is None else np.uint16 if spec.camera.bit_depth <= 16 else np.uint32
    images = np.empty((spec.count, k, spec.size, spec.size), dtype=out_dtype)
    sample_seqs = noise_seq.spawn(spec.count)
    for start, amp in Renderer(spec).chunks(coefficients, chunk):
        for i in range(start, start + len(amp)):
            a = amp[i - start]
            rng = np.random.default_rng(sample_seqs[i])
            if spec.camera is not None:
                images[i] = spec.camera.expose((a**2).numpy(), rng)
                continue
            a = _normalised(a)
            if spec.augment_strength is not None:
                g = torch.Generator().manual_seed(int(rng.integers(2**63)))
                a = augment(a[None], spec.augment_strength, g)[0]
            images[i] = a.numpy()
        step_progress("generating samples", start + len(amp), spec.count)
    return PhaseDiversitySet(
        images=images,
        diversity=np.asarray(spec.diversity),
        pixel_scale=spec.pixel_scale,
        kind="amplitude" if spec.camera is None else "intensity",
        coefficients=coefficients,
        saturation=float(spec.camera.full_scale) if spec.camera is not None else None,
        metadata={
            "generator": "aoctl.synthetic",
            "convention": "noll",
            "units": "waves",
            **spec.model_dump(mode="json"),
        },
    )
