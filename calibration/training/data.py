"""Training samples: protocol coefficients, the network's two planes, and target maps."""

from __future__ import annotations

import numpy as np
import torch

from aoctl.core.optics.pupil import coordinates
from aoctl.core.optics.zernike import zernike_basis

from ..protocol import sample_coefficients
from ..synthetic import Renderer, SyntheticSpec
from ..unet import TARGET_SCALE_WAVES, pupil_mask
from .settings import DataSettings


def synthetic_spec(data: DataSettings, size: int) -> SyntheticSpec:
    return SyntheticSpec(
        n_modes=data.modes,
        count=1,
        diversity=data.diversity,
        pixel_scale=data.pixel_scale,
        size=size,
        pupil_pixels=data.pupil_pixels,
    )


class SyntheticChunks:
    """Chunk k of `chunk` samples, drawn from seed (seed, k): amplitudes float16, coefficients."""

    def __init__(self, data: DataSettings, size: int, chunk: int, seed: int) -> None:
        self.spec = synthetic_spec(data, size)
        self.chunk, self.seed = chunk, seed
        self._renderer: Renderer | None = None  # built in the process that uses it

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_renderer": None}

    def coefficients(self, k: int) -> np.ndarray:
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, k]))
        return sample_coefficients(self.spec.n_modes, self.chunk, rng)

    def __call__(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        if self._renderer is None:
            self._renderer = Renderer(self.spec)
        c = self.coefficients(k)
        return self._renderer(c, chunk=self.chunk).astype(np.float16), c.astype(np.float32)


class TargetMaps:
    """Target wavefront maps (B, 1, H, W) / TARGET_SCALE_WAVES from Noll coefficients, masked."""

    def __init__(self, n_modes: int, size: int) -> None:
        c = coordinates(size)
        y, x = np.meshgrid(c, c, indexing="ij")
        mask = pupil_mask(size)
        basis = torch.as_tensor(zernike_basis(n_modes, x, y), dtype=torch.float32) * mask
        self.basis = basis.reshape(n_modes, -1) / TARGET_SCALE_WAVES
        self.size = size

    def __call__(self, coefficients: torch.Tensor) -> torch.Tensor:
        maps = coefficients.float() @ self.basis.to(coefficients.device)
        return maps.view(-1, 1, self.size, self.size)
