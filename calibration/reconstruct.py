"""Reconstruct Noll coefficients from a phase-diversity set with a chosen method.

The result is the JSON document of `aoctl reconstruct --json`:
{"convention": "noll", "units": "waves", "results": [{"coefficients": [...], "rms": ..., "seconds": ...}]}
with, where the input carries true coefficients, each result's residual RMS and efficiency.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict

from aoctl.config import ReconstructionConfig
from aoctl.optics.metrics import efficiency, residual_rms, wavefront_rms
from aoctl.optics.torch_device import resolve_device

from .batched_lbfgs import LbfgsOptions
from .dataset import PhaseDiversitySet
from .hybrid import HybridOptions, HybridReconstructor, NetworkReconstructor
from .lbfgs import LbfgsReconstructor, Reconstruction
from .network import TrainedNetwork, resolve_model_path


class SampleResult(BaseModel):
    model_config = ConfigDict(extra="forbid")

    coefficients: list[float]
    rms: float
    seconds: float
    objective: float | None
    evaluations: int
    residual_rms: float | None = None
    efficiency: float | None = None


class ReconstructionReport(BaseModel):
    model_config = ConfigDict(extra="forbid")

    convention: Literal["noll"] = "noll"
    units: Literal["waves"] = "waves"
    method: str
    modes: int
    results: list[SampleResult]


def _result(r, truth: np.ndarray | None) -> SampleResult:
    item = SampleResult(
        coefficients=[float(c) for c in r.coefficients],
        rms=float(wavefront_rms(r.coefficients)),
        seconds=r.seconds,
        objective=r.objective if np.isfinite(r.objective) else None,
        evaluations=r.evaluations,
    )
    if truth is not None:
        item.residual_rms = float(residual_rms(r.coefficients, truth))
        eff = float(efficiency(r.coefficients, truth))
        item.efficiency = eff if np.isfinite(eff) else None
    return item


def make_reconstructor(
    settings: ReconstructionConfig, shape: tuple[int, int], pixel_scale: float, diversity
) -> Callable[[np.ndarray, int], list[Reconstruction]]:
    """(amplitudes (S, K, H, W), index of their first sample) -> results, by `settings.method`.

    Built once (models, network) and reused for every batch.  Sample i draws its random
    starts from seed + i, whatever the batches.
    """
    device = resolve_device(settings.device)
    lbfgs = None
    if settings.method != "nn":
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
    if settings.method == "lbfgs":
        return lambda amplitudes, first: lbfgs.reconstruct_batch(
            amplitudes, diversity, settings.init, settings.starts, settings.seed + first
        )
    network = TrainedNetwork(resolve_model_path(settings.model, settings.modes), device=device)
    network.check(settings.modes, pixel_scale, shape, diversity)
    if settings.method == "nn":
        net = NetworkReconstructor(network, settings.modes, pixel_scale)
        return lambda amplitudes, first: net.reconstruct_batch(amplitudes, diversity)
    options = HybridOptions(fallback_starts=settings.fallback_starts, seed=settings.seed)
    hybrid = HybridReconstructor(network, lbfgs, pixel_scale, options)
    return lambda amplitudes, first: hybrid.reconstruct_batch(amplitudes, diversity, seed_offset=first)


def reconstruct_set(
    data: PhaseDiversitySet,
    settings: ReconstructionConfig,
    progress: Callable[[int, int], None] | None = None,
    batch_size: int = 16,
) -> ReconstructionReport:
    """Reconstruct every sample of `data` with `settings` (method, modes, init, starts, ...).

    Samples run in batches of `batch_size` (all their starts at once); sample i draws its
    random starts from seed + i whatever the batch size.
    """
    amplitudes = data.amplitudes()
    run = make_reconstructor(settings, data.shape, data.pixel_scale, data.diversity)
    results = []
    for lo in range(0, data.n_samples, batch_size):
        hi = min(lo + batch_size, data.n_samples)
        batch = run(amplitudes[lo:hi], lo)
        for i, r in zip(range(lo, hi), batch, strict=True):
            results.append(_result(r, None if data.coefficients is None else data.coefficients[i]))
        if progress is not None:
            progress(hi, data.n_samples)
    return ReconstructionReport(method=settings.method, modes=settings.modes, results=results)
