"""Calibration planning: the reference change the mirror can make from where it stands.

The calibration asks for a wavefront change; the mirror makes only what its influence
functions and its safety limits allow.  Moving the reference by what it can make (not by
what was asked) keeps the loop unsaturated and lands it where the plan did.
"""

from __future__ import annotations

import numpy as np

from .constrained_fit import constrained_lstsq
from .loop import DROPPED_MODE_WEIGHT, ClosedLoop

REALISABLE_FRACTION = 1.0  # share of the safety limits a planned change may use (docs/decisions.md)


def dm_to_zernike(loop: ClosedLoop) -> np.ndarray:
    """(M, E): Noll coefficients j = 1..M (waves) per volt of each electrode, M = DM_FIT_MODES (at
    least the reference's), from the loop's interaction matrix fitted with that many modes (so finer
    shapes do not alias into the first ones), the modes the loop drops taken out (ClosedLoop.kept_interaction)."""
    if loop.interaction is None:
        raise RuntimeError("measure the interaction matrix first")
    fit = loop.modal_fit_matrix()  # slopes -> Noll 2..M
    d = np.zeros((fit.shape[0] + 1, loop.interaction.shape[1]))
    d[1:] = fit @ (np.nan_to_num(loop.interaction) if loop.control is None else loop.kept_interaction())
    return d


def realisable(
    loop: ClosedLoop,
    change: np.ndarray,
    modes: int,
    fine: np.ndarray | None = None,
    pointing: np.ndarray | None = None,
) -> np.ndarray:
    """The part of a wavefront change (Noll, waves) the mirror can make from where the loop holds it.

    Voltages within REALISABLE_FRACTION of the safety limits, by least squares of the mirror's
    change (dm_to_zernike, in waves) against: `change` in Noll 4..modes, `fine` (or no change) in
    the finer modes up to the reference's N, no change beyond N (the mirror's finer shapes cost
    Strehl like any other); the modes the loop's SVD drops are used at the cost the loop's
    saturated step gives them, so the loop lands where this plans.  With `pointing` (Noll 2, 3 in
    waves) tip/tilt are held there too.  Returns the Noll change j = 1..N those voltages make, tip/tilt
    included (piston 0): the loop holds what they make rather than spend volts on tilt.
    """
    fitted = dm_to_zernike(loop)
    n = loop.modal.n_modes
    mirror = loop.channels.mirror
    now = loop.channels.total()
    want = np.zeros(len(fitted))
    want[:modes] = np.asarray(change, float)[:modes]
    if fine is not None:
        want[modes:n] = np.asarray(fine, float)[: n - modes] - loop.reference[modes:n]
    lim = mirror.command_limits
    f = REALISABLE_FRACTION
    inner = lim.model_copy(
        update={
            "min_v": lim.safe_v + f * (lim.min_v - lim.safe_v),
            "max_v": lim.safe_v + f * (lim.max_v - lim.safe_v),
            "max_neighbour_delta_v": f * lim.max_neighbour_delta_v,
        }
    )
    dropped = DROPPED_MODE_WEIGHT * np.linalg.norm(fitted[3:], 2) * loop.control.dropped
    others = now - loop.channels.get("loop")
    first = 3  # Noll 4 on; with `pointing`, tip/tilt too
    if pointing is not None:
        first = 1
        want[1:3] = np.asarray(pointing, float)[:2] - loop.reference[1:3]
    a = np.vstack([fitted[first:], dropped])
    target = np.concatenate([fitted[first:] @ now + want[first:], dropped @ others])
    q, r = np.linalg.qr(a)
    v = constrained_lstsq(r, q.T @ target, inner, mirror.neighbours, start=now)
    out = fitted[:n] @ (v - now)
    out[0] = 0.0  # piston: nothing to see
    return out
