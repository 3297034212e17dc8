"""The best volts the safety limits allow for a linear target: a quadratic programme by ADMM."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from drivers.projection import project

if TYPE_CHECKING:
    from drivers.safety_limits import SafetyLimits


class ConstrainedFit:
    """min |a v - target|^2 over the volts v the limits allow, for one `a` and many targets.

    ADMM on z = (volts, differences of neighbours) with z clipped to its bounds: exact
    projections and one linear system, factored once.  `solve` keeps its dual state, so a
    sequence of nearby targets (a saturated loop, step after step) starts where the last ended.
    """

    def __init__(self, a: np.ndarray, limits: SafetyLimits, neighbours: np.ndarray) -> None:
        a = np.asarray(a, float)
        self.limits = limits
        self.pairs = np.asarray(neighbours, int).reshape(-1, 2)
        n = a.shape[1]
        self.g = np.vstack([np.eye(n), np.eye(n)[self.pairs[:, 0]] - np.eye(n)[self.pairs[:, 1]]])  # z = g v
        limit = limits.max_neighbour_delta_v * (1 - 1e-6)
        self.lo = np.concatenate([np.full(n, limits.min_v), np.full(len(self.pairs), -limit)])
        self.hi = np.concatenate([np.full(n, limits.max_v), np.full(len(self.pairs), limit)])
        h = a.T @ a
        gg = self.g.T @ self.g
        self.rho = max(float(np.trace(h)) / float(np.trace(gg)), 1e-12)  # balances the fit and the constraints
        solve = np.linalg.inv(h + self.rho * gg)
        self._from_target = solve @ a.T  # v = _from_target @ target + _from_z @ (z - u)
        self._from_z = self.rho * solve @ self.g.T
        self._dual: np.ndarray | None = None

    def solve(
        self,
        target: np.ndarray,
        start: np.ndarray | None = None,
        iterations: int = 2000,
        tolerance: float = 1e-4,
    ) -> np.ndarray:
        """The allowed volts nearest the fit (residuals below `tolerance` volts), projected at the end."""
        base = self._from_target @ np.asarray(target, float)
        g, lo, hi, from_z = self.g, self.lo, self.hi, self._from_z
        v = np.zeros(g.shape[1]) if start is None else np.nan_to_num(np.asarray(start, float))
        z = np.clip(g @ v, lo, hi)
        u = np.zeros_like(z) if self._dual is None else self._dual
        for k in range(iterations):
            v = base + from_z @ (z - u)
            gv = g @ v
            z_old = z
            z = np.clip(gv + u, lo, hi)
            u = u + gv - z
            if k % 4 == 3 and np.max(np.abs(gv - z)) < tolerance and np.max(np.abs(z - z_old)) < tolerance:
                break
        self._dual = u
        return project(self.limits, v, self.pairs)


def constrained_lstsq(
    a: np.ndarray,
    target: np.ndarray,
    limits: SafetyLimits,
    neighbours: np.ndarray,
    start: np.ndarray | None = None,
    iterations: int = 2000,
    tolerance: float = 1e-4,
) -> np.ndarray:
    """Volts v within `limits` that minimise |a v - target|^2, for one target.

    `a` maps volts to anything linear (a wavefront map, Noll coefficients, slopes).  An
    unconstrained fit of a bimorph to high-order shapes asks for neighbour differences far
    beyond the limits for a small gain; this is the best the mirror can really do.  The result
    is always allowed.
    """
    return ConstrainedFit(a, limits, neighbours).solve(target, start, iterations=iterations, tolerance=tolerance)
