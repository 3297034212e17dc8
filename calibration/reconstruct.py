"""Reconstruct Noll coefficients from a phase-diversity set with a chosen method.

The result is the JSON document of `aoctl reconstruct --json`:
{"convention": "noll", "units": "waves", "results": [{"coefficients": [...], "rms": ..., "seconds": ...}]}
with, where the input carries true coefficients, each result's residual RMS and efficiency;
for fits to recorded frames the quality of the match per plane and a `warnings` list.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict

from aoctl.core.optics.metrics import efficiency, residual_rms, wavefront_rms
from aoctl.core.optics.torch_device import resolve_device
from aoctl.core.progress import StepCallback, silent

from .batched_lbfgs import LbfgsOptions
from .dataset import PhaseDiversitySet
from .frames import CameraNoise, prepare_set
from .hybrid import HybridOptions, HybridReconstructor, NetworkReconstructor
from .lbfgs import LbfgsReconstructor, Reconstruction, RecordedFrames
from .network import TrainedNetwork, resolve_model_path
from .quality import matched, plane_quality, warnings
from .settings import ReconstructionOptions

ObjectiveKind = Literal["frames", "ncc"]


class PlaneQuality(BaseModel):
    """How one plane's frame is explained by the fit (frame objective only)."""

    model_config = ConfigDict(extra="forbid")

    chi2_per_pixel: float
    unexplained: float
    light_outside: float
    flux: float
    background: float


class SampleResult(BaseModel):
    model_config = ConfigDict(extra="forbid")

    coefficients: list[float]
    rms: float
    seconds: float
    objective: float | None
    evaluations: int
    residual_rms: float | None = None
    efficiency: float | None = None
    # frames: each plane's fitted spot position, [rows, cols] pixels from pixel (H // 2, W // 2), and
    # the planes' RMS distance from their mean position (pixels)
    shift_px: list[list[float]] | None = None
    pointing_spread_px: float | None = None
    planes: list[PlaneQuality] | None = None
    # whether the search ended on a fit that explains its data (quality.matched): False is a
    # possible local minimum, said in warnings; None for the network alone
    matched: bool | None = None
    stage: str | None = None  # the search stage whose start gave the answer (lbfgs, repoint, misell, fallback)
    # samples across the model pupil the answer was refined on, where finer than the reconstructor's
    # (hybrid: its phase too steep for that one, calibration.sampling)
    pupil_pixels: int | None = None
    warnings: list[str] = []


class ReconstructionReport(BaseModel):
    model_config = ConfigDict(extra="forbid")

    convention: Literal["noll"] = "noll"
    units: Literal["waves"] = "waves"
    method: str
    stages: list[str] = []  # what the method may run, in order: network, lbfgs, repoint, misell, fallback
    objective: ObjectiveKind
    modes: int
    results: list[SampleResult]


def objective_kind(settings: ReconstructionOptions, data: PhaseDiversitySet) -> ObjectiveKind:
    if settings.objective != "auto":
        return settings.objective
    return "frames" if data.kind == "intensity" else "ncc"


def _result(r, truth: np.ndarray | None, notes: list[str], diversity) -> SampleResult:
    planes = plane_quality(r)
    item = SampleResult(
        coefficients=[float(c) for c in r.coefficients],
        rms=float(wavefront_rms(r.coefficients)),
        seconds=r.seconds,
        objective=r.objective if np.isfinite(r.objective) else None,
        evaluations=r.evaluations,
        shift_px=None if r.shift_px is None else np.asarray(r.shift_px, float).tolist(),
        pointing_spread_px=None if r.shift_px is None else pointing_spread(r.shift_px),
        planes=None if planes is None else [PlaneQuality(**p) for p in planes],
        matched=matched(r, len(diversity)),
        stage=r.stage if np.isfinite(r.objective) else None,
        pupil_pixels=r.pupil_pixels,
        warnings=[*notes, *warnings(r, diversity)],
    )
    if truth is not None:
        item.residual_rms = float(residual_rms(r.coefficients, truth))
        eff = float(efficiency(r.coefficients, truth))
        item.efficiency = eff if np.isfinite(eff) else None
    return item


def pointing_spread(shift_px: np.ndarray) -> float:
    """RMS distance (pixels) of the planes' spot positions (K, 2) from their mean."""
    d = np.asarray(shift_px, float) - np.mean(shift_px, axis=0)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def method_stages(settings: ReconstructionOptions, kind: ObjectiveKind) -> list[str]:
    """The stages `settings`' method may run on the objective `kind`, in order (the JSON report's `stages`)."""
    method = settings.resolved_method()
    if method == "nn":
        return ["network"]
    if method == "lbfgs":
        return ["lbfgs"]
    return hybrid_options(settings).stages(network=method == "hybrid", frames=kind == "frames")


def hybrid_options(settings: ReconstructionOptions) -> HybridOptions:
    return HybridOptions(fallback_starts=settings.fallback_starts, seed=settings.seed)


def make_reconstructor(
    settings: ReconstructionOptions, shape: tuple[int, int], pixel_scale: float, diversity
) -> Callable[[np.ndarray, int], list[Reconstruction]]:
    """(data, index of its first sample) -> results, by `settings`' method (`resolved_method`).

    The data are normalised amplitudes (S, K, H, W) for the NCC objective or
    `RecordedFrames` for the frame objective.

    Built once (models, network) and reused for every batch.  Sample i draws its random
    starts from seed + i, whatever the batches.
    """
    device = resolve_device(settings.device)
    method = settings.resolved_method()
    lbfgs = None
    if method != "nn":
        lbfgs = LbfgsReconstructor(
            settings.modes,
            shape=shape,
            pixel_scale=pixel_scale,
            pupil_pixels=settings.pupil_pixels,
            method=settings.method_fourier,
            shared_shift=settings.shared_shift,
            dtype=getattr(torch, settings.dtype),
            device=device,
            settings=LbfgsOptions(max_iter=settings.max_iter),
        )
    if method == "lbfgs":
        return lambda amplitudes, first: lbfgs.reconstruct_batch(
            amplitudes, diversity, settings.init, settings.starts, settings.seed + first
        )
    if method == "misell":
        staged = HybridReconstructor(None, lbfgs, pixel_scale, hybrid_options(settings))
        return lambda amplitudes, first: staged.reconstruct_batch(amplitudes, diversity, seed_offset=first)
    network = TrainedNetwork(resolve_model_path(settings.model, settings.modes), device=device)
    network.check(settings.modes, pixel_scale, shape, diversity)
    if method == "nn":
        net = NetworkReconstructor(network, settings.modes, pixel_scale)
        return lambda amplitudes, first: net.reconstruct_batch(amplitudes, diversity)
    hybrid = HybridReconstructor(network, lbfgs, pixel_scale, hybrid_options(settings))
    return lambda amplitudes, first: hybrid.reconstruct_batch(amplitudes, diversity, seed_offset=first)


def prepared_input(
    data: PhaseDiversitySet,
    kind: ObjectiveKind,
    saturation: float | None = None,
    camera: CameraNoise | None = None,
) -> tuple[np.ndarray | RecordedFrames, list[list[str]]]:
    """What the objective `kind` takes from `data`, and notes per sample (masked pixels, noise)."""
    if kind == "ncc":
        return data.amplitudes(), [[] for _ in range(data.n_samples)]
    prep = prepare_set(data, saturation, camera)
    return prep.frames, prep.notes


def reconstruct_set(
    data: PhaseDiversitySet,
    settings: ReconstructionOptions,
    step_progress: StepCallback = silent,
    batch_size: int = 16,
    saturation: float | None = None,
    camera: CameraNoise | None = None,
) -> ReconstructionReport:
    """Reconstruct every sample of `data` with `settings` (method, objective, modes, init, ...).

    Samples run in batches of `batch_size` (all their starts at once); sample i draws its
    random starts from seed + i whatever the batch size.  `saturation` (units of the
    images) and `camera` override what the set carries.
    """
    kind = objective_kind(settings, data)
    inputs, notes = prepared_input(data, kind, saturation, camera)
    run = make_reconstructor(settings, data.shape, data.pixel_scale, data.diversity)
    results = []
    for lo in range(0, data.n_samples, batch_size):
        hi = min(lo + batch_size, data.n_samples)
        batch = run(inputs[lo:hi], lo)
        for i, r in zip(range(lo, hi), batch, strict=True):
            truth = None if data.coefficients is None else data.coefficients[i]
            results.append(_result(r, truth, notes[i], data.diversity))
        step_progress(f"reconstructing ({settings.resolved_method()})", hi, data.n_samples)
    return ReconstructionReport(
        method=settings.resolved_method(),
        stages=method_stages(settings, kind),
        objective=kind,
        modes=settings.modes,
        results=results,
    )
