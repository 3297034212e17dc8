"""An independent check of what reached a mirror's electrodes: every vector the emulated
controller's outputs took, against the absolute, neighbour and step limits (V)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def audit_outputs(
    outputs: list[tuple[float, np.ndarray]],
    to_volts: Callable[[np.ndarray], np.ndarray],
    min_v: float,
    max_v: float,
    max_neighbour_delta_v: float,
    max_step_v: float,
    pairs: np.ndarray,
    tolerance_v: float = 1e-6,
) -> list[str]:
    """One line per breach, in time order; [] when every vector and every step kept the limits.

    The first vector (what the outputs held before anyone drove them) is checked for steps only.
    """
    out: list[str] = []
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    prev = None
    for k, (t, codes) in enumerate(outputs):
        v = to_volts(codes)
        if k:
            if v.min() < min_v - tolerance_v or v.max() > max_v + tolerance_v:
                out.append(f"vector {k} (t={t:.3f}): {v.min():.3f}..{v.max():.3f} V outside [{min_v}, {max_v}]")
            if len(pairs):
                d = float(np.max(np.abs(v[pairs[:, 0]] - v[pairs[:, 1]])))
                if d > max_neighbour_delta_v + tolerance_v:
                    out.append(f"vector {k} (t={t:.3f}): neighbours {d:.3f} V apart")
        if prev is not None:
            step = float(np.max(np.abs(v - prev)))
            if step > max_step_v + tolerance_v:
                out.append(f"vector {k} (t={t:.3f}): a step of {step:.3f} V")
        prev = v
    return out
