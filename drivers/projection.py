"""The nearest-looking vector the safety limits allow: clip, then pull violating neighbours together.

A heuristic for callers that saturate rather than fail: the loop's constrained fit
(aoctl/control/constrained_fit.py) ends with it, and the interlock's ramp uses it where rounding
to DAC codes pushed a ramp point past a limit.  `SafeMirror.apply` still checks every result.
"""

from __future__ import annotations

import numpy as np

from .safety_limits import SafetyLimits


def project(limits: SafetyLimits, volts: np.ndarray, neighbours: np.ndarray, iterations: int = 200) -> np.ndarray:
    """The allowed vector (V) found from `volts` by clipping to the absolute limits, then moving each
    pair of neighbours that is too far apart towards each other, `iterations` times at most."""
    v = np.clip(np.nan_to_num(np.asarray(volts, float), nan=limits.safe_v), limits.min_v, limits.max_v)
    if not len(neighbours):
        return v
    i, j = neighbours[:, 0], neighbours[:, 1]
    n = len(v)
    limit = limits.max_neighbour_delta_v * (1 - 1e-6)
    for _ in range(iterations):
        d = v[i] - v[j]
        excess = np.sign(d) * np.maximum(np.abs(d) - limit, 0.0)
        hit = excess != 0
        if not hit.any():
            break
        corr = np.bincount(j, excess / 2, n) - np.bincount(i, excess / 2, n)
        counts = np.bincount(i, hit, n) + np.bincount(j, hit, n)
        v = np.clip(v + corr / np.maximum(counts, 1), limits.min_v, limits.max_v)
    return v
