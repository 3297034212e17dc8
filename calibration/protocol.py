"""The paper protocol's distribution of Zernike coefficients (Rodimkov et al. sec. 3.1; docs/method.md)."""

from __future__ import annotations

import numpy as np

from aoctl.core.optics.zernike import radial_order


def radial_orders(n_modes: int) -> np.ndarray:
    """Radial order n_j of Noll modes j = 1..n_modes."""
    return np.array([radial_order(j) for j in range(1, n_modes + 1)])


def sample_coefficients(n_modes: int, count: int, rng: np.random.Generator, scale: float | None = None) -> np.ndarray:
    """(count, n_modes) Noll coefficients in waves: a_1..a_3 = 0, a_j ~ U(-1, 1) / n_j for j >= 4,
    then the whole vector times one s ~ U(0, 1) per sample (or the given `scale`)."""
    if n_modes < 4:
        raise ValueError(f"the protocol needs at least 4 modes (defocus and up), got {n_modes}")
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    a = np.zeros((count, n_modes))
    a[:, 3:] = rng.uniform(-1.0, 1.0, (count, n_modes - 3)) / radial_orders(n_modes)[3:]
    s = rng.uniform(0.0, 1.0, (count, 1)) if scale is None else np.full((count, 1), float(scale))
    return a * s
