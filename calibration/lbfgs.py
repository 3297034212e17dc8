"""Classical phase-diversity reconstruction: L-BFGS on the NCC objective (Rodimkov et al. sec. 3.4).

All samples and starts run as one batch of independent L-BFGS problems
(`batched_lbfgs`), whose objective evaluations are batched through the imaging model.

Field amplitudes go to the paper's NCC objective, which is blind to the spot's position:
only Noll modes j >= 4 are optimised there.  Recorded frames (`RecordedFrames`) go to the
frame objective, which also fits where each plane's spot lies on the camera, to a fraction
of a pixel: by default each plane its own tip and tilt (`pointing`, the beam moves between
the exposures of a set), with `shared_shift` one pair for all planes.  Those are nuisance
parameters, returned per plane as `shift_px`.  Either way piston and tip/tilt are reported
as 0 in the coefficients.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from aoctl.core.cancel import raise_if_cancelled
from aoctl.core.errors import AoctlError
from aoctl.core.optics.imaging import PhaseDiversityModel
from aoctl.core.optics.pupil import PupilSpec

from .batched_lbfgs import LbfgsOptions, minimise_batch
from .frame_objective import TILT, TIP, FrameObjective, PlaneFit, tilt_per_pixel
from .objective import NCCObjective
from .protocol import sample_coefficients

FIRST_FREE = 3  # coefficient index of Noll j = 4
FIRST_FREE_FRAMES = TIP  # frames: tip and tilt are fitted too


@dataclass(frozen=True)
class RecordedFrames:
    """Camera frames (S, K, H, W) in ADU and the weight of each pixel (1 / variance, 0 = masked).

    `preview`: the same frames as normalised amplitudes, for a network's first guess.
    """

    images: np.ndarray
    weights: np.ndarray
    preview: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.images.ndim != 4 or self.weights.shape != self.images.shape:
            raise ValueError(f"frames and weights must be (S, K, H, W), got {self.images.shape}, {self.weights.shape}")

    def __len__(self) -> int:
        return self.images.shape[0]

    def __getitem__(self, index) -> RecordedFrames:
        preview = None if self.preview is None else self.preview[index]
        return RecordedFrames(self.images[index], self.weights[index], preview)


class _Layout:
    """The free parameters of one L-BFGS problem: coefficients from index `first`, then each
    of `n_planes` planes' tip and tilt (waves of Z_2, Z_3; none where the pointing is shared)."""

    def __init__(self, n_modes: int, first: int, n_planes: int) -> None:
        self.n_modes, self.first, self.n_planes = n_modes, first, n_planes

    def pack(self, coefficients: np.ndarray, tilts: np.ndarray | None) -> np.ndarray:
        """(P, n_modes) coefficients and (P, K, 2) tilts -> (P, F) free parameters."""
        free = coefficients[:, self.first :]
        if not self.n_planes:
            if tilts is not None and self.first <= TIP:  # shared: the planes' mean pointing starts a's
                free = free.copy()
                free[:, TIP - self.first : TILT + 1 - self.first] += tilts.mean(axis=1)
            return free
        return np.concatenate([free, tilts.reshape(len(free), -1)], axis=1)

    def unpack(self, free: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(P, F) -> coefficients (P, n_modes) and tilts (P, K, 2) or None."""
        a = free.new_zeros(free.shape[0], self.n_modes)
        n = self.n_modes - self.first
        a[:, self.first :] = free[:, :n]
        return a, (free[:, n:].reshape(-1, self.n_planes, 2) if self.n_planes else None)

    def unpack_numpy(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        a, tilt = self.unpack(torch.as_tensor(np.asarray(x, float)[None]))
        return a[0].numpy(), None if tilt is None else tilt[0].numpy()

    def pack_gradient(self, grad_a: torch.Tensor, grad_t: torch.Tensor | None) -> torch.Tensor:
        g = grad_a[:, self.first :]
        return g if grad_t is None else torch.cat([g, grad_t.reshape(len(g), -1)], dim=1)


def pointing_start(frames: RecordedFrames, pixel_scale: float) -> np.ndarray:
    """(S, K, 2) starting tip and tilt (waves of Z_2, Z_3) of each plane: its centroid on the camera.

    Each centroid is taken above the plane's 2nd-percentile level, on its trusted pixels only.  Defocus
    does not move a centroid; the aberration moves every plane's alike (its coma and tilt), which the fit
    then takes up.  Each plane its own start, the common part included: the in-focus spot's basin is about
    lambda F/D wide, so started on the axis it was left behind when the planes lay 6-9 px off it (3 of 24
    tuning samples, seed 2030), while the defocused planes, whose basins are wide, found their places.
    """
    images, weights = np.asarray(frames.images, float), np.asarray(frames.weights, float)
    h, w = images.shape[-2:]
    usable = weights > 0
    level = np.array(
        [[np.percentile(f[u], 2.0) for f, u in zip(s, su, strict=True)] for s, su in zip(images, usable, strict=True)]
    )
    signal = np.where(usable, np.clip(images - level[..., None, None], 0.0, None), 0.0)
    total = np.maximum(signal.sum(axis=(-2, -1)), np.finfo(float).tiny)
    rows = (signal.sum(axis=-1) @ np.arange(h)) / total - h // 2
    cols = (signal.sum(axis=-2) @ np.arange(w)) / total - w // 2
    return np.stack([cols, rows], axis=-1) * tilt_per_pixel(pixel_scale)  # (S, K, 2): x, y


class ReconstructionError(AoctlError):
    """The optimisation itself failed (never returned as a value)."""


Init = Literal["zero", "random"]


def default_pupil_pixels(n_modes: int) -> int:
    """Model pupil sampling that keeps the sampling floor well under the method's accuracy.

    Measured on data made at 512 pixels (bench/sampling_floor.py, BENCHMARKS.md): 128 pixels
    floor at 1e-4 waves up to radial order 6 (28 modes); higher orders need 256.
    """
    return 128 if n_modes <= 28 else 256


@dataclass
class Reconstruction:
    """Result of one sample: Noll coefficients (waves), objective value, effort."""

    coefficients: np.ndarray
    objective: float
    seconds: float
    evaluations: int
    start: int = 0
    all_objectives: list[float] = field(default_factory=list)
    stage: str = "lbfgs"  # the search stage whose start gave this answer (hybrid: lbfgs, repoint, misell, fallback)
    # frames: each plane's fitted tip and tilt, (K, 2) waves of (Z_2, Z_3), and the spot's
    # position it gives, (K, 2) pixels (rows, cols) from pixel (H // 2, W // 2)
    pointing: np.ndarray | None = None
    shift_px: np.ndarray | None = None
    fit: dict | None = None  # frames: per plane flux, background, r2, inside (lists of K floats)
    pupil_pixels: int | None = None  # where the answer was refined on a finer model than the reconstructor's


class LbfgsReconstructor:
    """Reconstructs Noll coefficients from field amplitudes on any set of diversity planes."""

    def __init__(
        self,
        n_modes: int,
        shape: tuple[int, int] = (128, 128),
        pixel_scale: float = 0.25,
        pupil_pixels: int | None = None,
        method: Literal["mft", "fft"] = "mft",
        shared_shift: bool = False,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
        settings: LbfgsOptions | None = None,
        chunk: int = 32,
    ) -> None:
        if n_modes < 4:
            raise ValueError(f"reconstruction needs at least 4 modes (defocus and up), got {n_modes}")
        self.n_modes = n_modes
        self.shared_shift = shared_shift
        self.settings = settings or LbfgsOptions()
        self.chunk = int(chunk)
        self.pupil_pixels = pupil_pixels or default_pupil_pixels(n_modes)
        pupil = PupilSpec(n_pixels=self.pupil_pixels)
        self.model = PhaseDiversityModel(n_modes, pupil, shape, pixel_scale, method, dtype, device)

    def resampled(self, pupil_pixels: int) -> LbfgsReconstructor:
        """The same reconstructor on a model pupil of `pupil_pixels` samples across."""
        m = self.model
        return LbfgsReconstructor(
            self.n_modes,
            shape=m.shape,
            pixel_scale=m.pixel_scale,
            pupil_pixels=pupil_pixels,
            method=m.propagator.method,
            shared_shift=self.shared_shift,
            dtype=m.dtype,
            device=m.device,
            settings=self.settings,
            chunk=self.chunk,
        )

    def objective(self, data: np.ndarray | RecordedFrames, diversity: np.ndarray) -> NCCObjective | FrameObjective:
        """The frame objective for recorded frames, the paper's NCC for field amplitudes."""
        if isinstance(data, RecordedFrames):
            return FrameObjective(self.model, data.images, data.weights, diversity)
        return NCCObjective(self.model, torch.as_tensor(np.asarray(data)), diversity, self.shared_shift)

    def _evaluator(self, objective: NCCObjective | FrameObjective, sample_of: np.ndarray, layout: _Layout):
        """The batched objective over the free parameters (`layout`) for minimise_batch."""
        m = self.model

        def evaluate(problems: np.ndarray, free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            raise_if_cancelled()  # a job's cancel (or the daemon's SIGTERM) stops the search within one evaluation
            f = np.empty(len(problems))
            g = np.empty((len(problems), free.shape[1]))
            for lo in range(0, len(problems), self.chunk):
                hi = min(lo + self.chunk, len(problems))
                a, tilt = layout.unpack(torch.as_tensor(free[lo:hi], dtype=m.dtype, device=m.device))
                rows = sample_of[problems[lo:hi]].tolist()
                if tilt is None:
                    value, grad_a = objective.value_and_grad(a, rows=rows)
                    grad_t = None
                else:
                    value, grad_a, grad_t = objective.value_and_grad(a, rows=rows, plane_tilt=tilt)
                f[lo:hi] = value.double().cpu().numpy()
                g[lo:hi] = layout.pack_gradient(grad_a, grad_t).double().cpu().numpy()
            return f, g

        return evaluate

    def starts(self, init: Init | np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
        """(count, n_modes) starting points: zeros, protocol samples, or a given vector."""
        if isinstance(init, str):
            if init == "zero":
                return np.zeros((count, self.n_modes))
            if init == "random":
                return sample_coefficients(self.n_modes, count, rng)
            raise ValueError(f"init must be 'zero', 'random' or an array, got {init!r}")
        start = np.zeros(self.n_modes)
        given = np.asarray(init, float).ravel()[: self.n_modes]
        start[: given.size] = given
        return np.repeat(start[None], count, axis=0)

    def reconstruct(
        self,
        amplitudes: np.ndarray,
        diversity: np.ndarray,
        init: Init | np.ndarray = "zero",
        n_starts: int = 1,
        seed: int = 0,
    ) -> Reconstruction:
        """Best of `n_starts` L-BFGS runs on one sample of amplitudes (K, H, W)."""
        init = init if isinstance(init, str) else np.asarray(init, float)[None]
        return self.reconstruct_batch(np.asarray(amplitudes)[None], diversity, init, n_starts, seed)[0]

    def reconstruct_batch(
        self,
        data: np.ndarray | RecordedFrames,
        diversity: np.ndarray,
        init: Init | np.ndarray = "zero",
        n_starts: int = 1,
        seed: int = 0,
    ) -> list[Reconstruction]:
        """Best of `n_starts` runs for each sample of (S, K, H, W) amplitudes or frames, as one batch.

        Sample i draws its random starts from seed + i.  `seconds` is the batch's wall time
        divided by S.
        """
        a = data.images if isinstance(data, RecordedFrames) else np.asarray(data)
        if a.ndim != 4:
            raise ValueError(f"a batch of data must be (S, K, H, W), got {a.shape}")
        if n_starts < 1:
            raise ValueError(f"starts must be >= 1, got {n_starts}")
        inits = np.asarray(init, float) if not isinstance(init, str) else None
        starts = np.stack(
            [
                self.starts(init if inits is None else inits[i], n_starts, np.random.default_rng(seed + i))
                for i in range(a.shape[0])
            ]
        )
        return self.reconstruct_starts(data, diversity, starts)

    def layout(self, frames: bool, n_planes: int) -> _Layout:
        """Which parameters L-BFGS moves: modes from j = 4, and each plane's tip and tilt unless the
        planes share their pointing (then frames fit one pair in the coefficients, NCC none: it
        matches the planes at one whole-pixel shift)."""
        if not self.shared_shift:
            return _Layout(self.n_modes, FIRST_FREE, n_planes)
        return _Layout(self.n_modes, FIRST_FREE_FRAMES if frames else FIRST_FREE, 0)

    def reconstruct_starts(
        self,
        data: np.ndarray | RecordedFrames,
        diversity: np.ndarray,
        starts: np.ndarray,
        settings: LbfgsOptions | None = None,
        pointing: np.ndarray | None = None,
    ) -> list[Reconstruction]:
        """Best of the given starts (S, P, n_modes) for each sample of (S, K, H, W), as one batch.

        `data` is field amplitudes (NCC objective) or `RecordedFrames` (frame objective).
        `settings` overrides the reconstructor's stopping rules for this call.  `pointing`
        (S, K, 2) or (S, P, K, 2), frames only: each plane's starting tip and tilt in waves
        of (Z_2, Z_3); by default `pointing_start` (each plane's centroid).  `seconds` is
        the batch's wall time divided by S.
        """
        t0 = time.perf_counter()
        frames = isinstance(data, RecordedFrames)
        shape = data.images.shape if frames else np.shape(data)
        starts = np.asarray(starts, float)
        n_samples = shape[0]
        if len(shape) != 4 or starts.ndim != 3 or starts.shape[0] != n_samples or starts.shape[2] != self.n_modes:
            raise ValueError(
                f"need data (S, K, H, W) and starts (S, P, {self.n_modes}); got {shape} and {starts.shape}"
            )
        n_starts, n_planes = starts.shape[1], shape[1]
        objective = self.objective(data, diversity)
        sample_of = np.repeat(np.arange(n_samples), n_starts)
        layout = self.layout(frames, n_planes)
        tilts = None
        if frames or layout.n_planes:
            if pointing is None:
                # per-plane frames: each plane's centroid.  Shared frames: on the axis (docs/frames.md
                # measured it better than a centroid for one shared position).  NCC: its data were centred
                # plane by plane (preprocess.centre_on_mass)
                per_plane = frames and layout.n_planes
                pointing = (
                    pointing_start(data, self.model.pixel_scale) if per_plane else np.zeros((n_samples, n_planes, 2))
                )
            tilts = np.asarray(pointing, float)
            if tilts.ndim == 3:
                tilts = np.repeat(tilts[:, None], n_starts, axis=1)
            if tilts.shape != (n_samples, n_starts, n_planes, 2):
                raise ValueError(f"pointing must be (S, K, 2) or (S, P, K, 2), got {np.shape(pointing)}")
            tilts = tilts.reshape(-1, n_planes, 2)
        solutions = minimise_batch(
            self._evaluator(objective, sample_of, layout),
            layout.pack(starts.reshape(-1, self.n_modes), tilts),
            settings or self.settings,
        )
        seconds = (time.perf_counter() - t0) / n_samples
        results = []
        for i in range(n_samples):
            mine = solutions[i * n_starts : (i + 1) * n_starts]
            if not all(np.isfinite(sol.f) and np.all(np.isfinite(sol.x)) for sol in mine):
                raise ReconstructionError(f"L-BFGS produced a non-finite result for sample {i}")
            best = int(np.argmin([sol.f for sol in mine]))
            full, tilt = layout.unpack_numpy(mine[best].x)
            coefficients = full.copy()
            coefficients[:FIRST_FREE] = 0.0
            result = Reconstruction(
                coefficients=coefficients,
                objective=mine[best].f,
                seconds=seconds,
                evaluations=sum(sol.evaluations for sol in mine),
                start=best,
                all_objectives=[sol.f for sol in mine],
            )
            if frames:
                self._describe_fit(result, objective, full, tilt, i)
            elif tilt is not None:  # NCC: the sub-pixel part only (each plane also has its whole-pixel shift)
                result.pointing = tilt.copy()
            results.append(result)
        return results

    def _describe_fit(
        self, result: Reconstruction, objective: FrameObjective, full: np.ndarray, tilt: np.ndarray | None, sample: int
    ) -> None:
        """Each plane's pointing and the closed-form part of the fit, for the quality report."""
        n_planes = objective.n_planes
        if tilt is None:  # one pair shared by every plane: the coefficients' tip and tilt
            tilt = np.repeat(full[None, TIP : TILT + 1], n_planes, axis=0)
            full = full.copy()
            full[TIP : TILT + 1] = 0.0
        result.pointing = tilt.copy()
        result.shift_px = tilt[:, ::-1] / tilt_per_pixel(self.model.pixel_scale)  # (Z_3, Z_2) = (rows, cols)
        m = self.model
        a = torch.as_tensor(full[None], dtype=m.dtype, device=m.device)
        t = torch.as_tensor(tilt[None], dtype=m.dtype, device=m.device)
        fit: PlaneFit = objective.fit(a, rows=[sample], plane_tilt=t)
        result.fit = {
            name: [float(v) for v in getattr(fit, name)[0].double().cpu()]
            for name in ("flux", "background", "chi2", "r2", "inside", "pixels")
        }
