"""Classical phase-diversity reconstruction: torch L-BFGS on the NCC objective (paper 3.4).

Only Noll modes j >= 4 are optimised; piston and tip/tilt are not sensed by the
shift-invariant objective and are reported as 0.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from aoctl.optics.allocator import keep_freed_memory
from aoctl.optics.imaging import PhaseDiversityModel
from aoctl.optics.pupil import PupilSpec

from .objective import NCCObjective
from .protocol import sample_coefficients

FIRST_FREE = 3  # coefficient index of Noll j = 4
Init = Literal["zero", "random"]


def default_pupil_pixels(n_modes: int) -> int:
    """Model pupil sampling that keeps the sampling floor well under the method's accuracy.

    Measured on data made at 512 pixels (tests/test_sampling.py, BENCHMARKS.md): 128 pixels
    suffice up to radial order 6 (28 modes); higher orders need 256.
    """
    return 128 if n_modes <= 28 else 256


@dataclass(frozen=True)
class LbfgsSettings:
    """Paper 3.4 stopping criteria; strong-Wolfe line search; `max_iter` bounds the work."""

    max_iter: int = 500
    tolerance_grad: float = 1e-7
    tolerance_change: float = 1e-9
    history_size: int = 100


@dataclass
class Reconstruction:
    """Result of one sample: Noll coefficients (waves), objective value, effort."""

    coefficients: np.ndarray
    objective: float
    seconds: float
    evaluations: int
    start: int = 0
    all_objectives: list[float] = field(default_factory=list)


class LbfgsReconstructor:
    """Reconstructs Noll coefficients from field amplitudes on any set of diversity planes."""

    def __init__(
        self,
        n_modes: int,
        shape: tuple[int, int] = (128, 128),
        pixel_scale: float = 0.25,
        pupil_pixels: int | None = None,
        method: Literal["mft", "fft"] = "mft",
        shared_shift: bool = True,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
        settings: LbfgsSettings | None = None,
    ) -> None:
        if n_modes < 4:
            raise ValueError(f"reconstruction needs at least 4 modes (defocus and up), got {n_modes}")
        keep_freed_memory()
        self.n_modes = n_modes
        self.shared_shift = shared_shift
        self.settings = settings or LbfgsSettings()
        pupil = PupilSpec(n_pixels=pupil_pixels or default_pupil_pixels(n_modes))
        self.model = PhaseDiversityModel(n_modes, pupil, shape, pixel_scale, method, dtype, device)

    def objective(self, amplitudes: np.ndarray, diversity: np.ndarray) -> NCCObjective:
        return NCCObjective(self.model, torch.as_tensor(amplitudes), diversity, self.shared_shift)

    def refine(self, objective: NCCObjective, start: np.ndarray) -> tuple[np.ndarray, float, int]:
        """L-BFGS from `start` (n_modes,); returns (coefficients, objective, evaluations)."""
        m = self.model
        fixed = torch.zeros(FIRST_FREE, dtype=m.dtype, device=m.device)
        free = torch.tensor(np.asarray(start, float)[FIRST_FREE:], dtype=m.dtype, device=m.device)
        free.requires_grad_(True)
        s = self.settings
        opt = torch.optim.LBFGS(
            [free],
            lr=1.0,
            max_iter=s.max_iter,
            max_eval=int(s.max_iter * 1.25),
            tolerance_grad=s.tolerance_grad,
            tolerance_change=s.tolerance_change,
            history_size=s.history_size,
            line_search_fn="strong_wolfe",
        )
        evaluations = 0

        def closure() -> torch.Tensor:
            nonlocal evaluations
            evaluations += 1
            value, grad = objective.value_and_grad(torch.cat([fixed, free.detach()])[None])
            free.grad = grad[0, FIRST_FREE:].to(free.dtype)
            return value[0]

        opt.step(closure)
        with torch.no_grad():
            final = torch.cat([fixed, free])
            value = float(objective(final[None])[0])
            coefficients = final.double().cpu().numpy()
        return coefficients, value, evaluations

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
        if n_starts < 1:
            raise ValueError(f"starts must be >= 1, got {n_starts}")
        t0 = time.perf_counter()
        objective = self.objective(amplitudes, diversity)
        rng = np.random.default_rng(seed)
        best: tuple[np.ndarray, float, int] | None = None
        values, evaluations, best_start = [], 0, 0
        for i, start in enumerate(self.starts(init, n_starts, rng)):
            coefficients, value, n_eval = self.refine(objective, start)
            values.append(value)
            evaluations += n_eval
            if best is None or value < best[1]:
                best, best_start = (coefficients, value, n_eval), i
        assert best is not None
        return Reconstruction(
            coefficients=best[0],
            objective=best[1],
            seconds=time.perf_counter() - t0,
            evaluations=evaluations,
            start=best_start,
            all_objectives=values,
        )

    def reconstruct_batch(
        self,
        amplitudes: np.ndarray,
        diversity: np.ndarray,
        init: Init | np.ndarray = "zero",
        n_starts: int = 1,
        seed: int = 0,
    ) -> list[Reconstruction]:
        """Each sample of (S, K, H, W) amplitudes in turn; sample i uses seed + i for its starts."""
        a = np.asarray(amplitudes)
        if a.ndim != 4:
            raise ValueError(f"a batch of amplitudes must be (S, K, H, W), got {a.shape}")
        inits = np.asarray(init) if not isinstance(init, str) else None
        return [
            self.reconstruct(a[i], diversity, init if inits is None else inits[i], n_starts, seed + i)
            for i in range(a.shape[0])
        ]
