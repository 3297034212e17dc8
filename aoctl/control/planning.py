"""Calibration planning: the reference change the mirror can make from where it stands.

The calibration asks for a wavefront change; the mirror makes only what its influence
functions and its safety limits allow.  Moving the reference by what it can make (not by
what was asked) keeps the loop unsaturated and lands it where the plan did.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .constrained_fit import constrained_lstsq
from .loop import DROPPED_MODE_WEIGHT, ClosedLoop
from .registration import PROBE_ORDER, probe_directions
from .shape_registration import COMA_PROBE_ORDER, SHAPE_PROBE_ORDER, SHAPE_PROBE_WAVES
from .unseen import rest_volts, unseen_part

REALISABLE_FRACTION = 1.0  # share of the safety limits a planned change may use (docs/decisions.md)
# Volts a plan may move the unseen modes (unseen.py) at the limits only where the room they make buys this
# much Strehl (Marechal, of the planned change's shortfall); and it counts as moving them above this many volts
UNSEEN_WORTH_STREHL = 0.001
UNSEEN_SLACK_V = 1.0
# With hold_pointing and a budget, the pointing moves only where holding it exactly costs this much Strehl (as
# UNSEEN_WORTH_STREHL): on a mirror whose tilt it does not need, the spot stays put (docs/decisions.md)
POINTING_WORTH_STREHL = 0.001
LAMBDA_D_PER_WAVE = 4.0  # the focal spot moves 4 lambda/D per wave (RMS) of Noll 2 or 3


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


@dataclass(frozen=True)
class PlannedChange:
    """What plan_change gives: the change the mirror makes, and what the unseen modes did for it."""

    change: np.ndarray  # Noll j = 1..N, waves
    room_strehl: float | None  # the Strehl share (Marechal) the unseen modes' room bought; None: held at rest
    pointing_cost_strehl: float | None = None  # the Strehl share holding the pointing cost; None: not held


def realisable(
    loop: ClosedLoop,
    change: np.ndarray,
    modes: int,
    fine: np.ndarray | None = None,
    pointing: np.ndarray | None = None,
) -> np.ndarray:
    """The part of a wavefront change (Noll, waves) the mirror can make from where the loop holds it
    (plan_change's change)."""
    return plan_change(loop, change, modes, fine, pointing).change


def plan_change(
    loop: ClosedLoop,
    change: np.ndarray,
    modes: int,
    fine: np.ndarray | None = None,
    pointing: np.ndarray | None = None,
    budget_waves: float = 0.0,
) -> PlannedChange:
    """The part of a wavefront change (Noll, waves) the mirror can make from where the loop holds it.

    Voltages within REALISABLE_FRACTION of the safety limits, by least squares of the mirror's
    change (dm_to_zernike, in waves) against: `change` in Noll 4..modes, `fine` (or no change) in
    the finer modes up to the reference's N, no change beyond N (the mirror's finer shapes cost
    Strehl like any other); the modes the loop's SVD drops are used at the cost the loop's
    saturated step gives them, away from rest (unseen.rest_volts), so the loop lands where this
    plans, and only where the room they make is worth UNSEEN_WORTH_STREHL (else they stay at rest).
    With `pointing` (Noll 2, 3 in waves) tip/tilt are held there too, and the plan without them says
    what holding them costs; where that is POINTING_WORTH_STREHL or more they are held within
    `budget_waves` of it (RMS of Noll 2, 3: LAMBDA_D_PER_WAVE) in the free plan's direction.
    Returns the Noll change j = 1..N those voltages make, tip/tilt included (piston 0): the loop
    holds what they make rather than spend volts on tilt.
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
    rest = rest_volts(lim, len(now))
    goal = fitted @ now + want

    def plan(first: int, weight: float) -> tuple[np.ndarray, float]:
        """Volts within `inner` fitting Noll first+1.. with the unseen modes at `weight` x the strongest
        mode's cost from rest, and the squared shortfall (waves^2) in those modes."""
        dropped = weight * np.linalg.norm(fitted[3:], 2) * loop.control.dropped
        q, r = np.linalg.qr(np.vstack([fitted[first:], dropped]))
        target = q.T @ np.concatenate([goal[first:], dropped @ rest])
        v = constrained_lstsq(r, target, inner, mirror.neighbours, start=now)
        return v, float(np.sum((fitted[first:] @ v - goal[first:]) ** 2))

    def solve(first: int) -> tuple[np.ndarray, float | None]:
        """plan()'s volts, the unseen modes moved only where their room is worth it; and what it bought."""
        v, missed = plan(first, DROPPED_MODE_WEIGHT)
        if np.abs(unseen_part(loop.control.dropped, v, rest)).max(initial=0.0) <= UNSEEN_SLACK_V:
            return v, None
        held, missed_held = plan(first, 1.0)
        room = marechal_share(missed_held - missed)
        return (held, None) if room < UNSEEN_WORTH_STREHL else (v, room)  # room not worth the stroke: held

    def shortfall(v: np.ndarray) -> float:
        """The squared shortfall (waves^2) in Noll 4 on."""
        return float(np.sum((fitted[3:] @ v - goal[3:]) ** 2))

    if pointing is None:
        v, room = solve(3)  # Noll 4 on
        cost = None
    else:  # tip/tilt held at `pointing`; within the budget where holding them exactly costs Strehl
        held_at = np.asarray(pointing, float)[:2]
        goal[1:3] += held_at - loop.reference[1:3]
        v, room = solve(1)
        free_v, _ = plan(3, DROPPED_MODE_WEIGHT)
        cost = marechal_share(shortfall(v) - shortfall(free_v))
        if budget_waves > 0 and cost >= POINTING_WORTH_STREHL:
            moved = fitted[1:3] @ (free_v - now) + loop.reference[1:3] - held_at
            size = float(np.linalg.norm(moved))
            goal[1:3] += moved if size <= budget_waves else moved * budget_waves / size
            v, room = solve(1)
            cost = marechal_share(shortfall(v) - shortfall(free_v))
    out = fitted[:n] @ (v - now)
    out[0] = 0.0  # piston: nothing to see
    return PlannedChange(out, room, cost)


def marechal_share(extra_waves2: float) -> float:
    """The share of the Strehl ratio an extra squared wavefront error (waves^2) costs (Marechal), 0 when none."""
    return float(1.0 - np.exp(-((2 * np.pi) ** 2) * max(extra_waves2, 0.0)))


def tilt_probes(loop: ClosedLoop, reference: np.ndarray, modes: int, waves: float) -> list[np.ndarray]:
    """The reference changes (Noll j = 1..N, waves) that make `waves` of Noll 2 and 3 each way (PROBE_ORDER),
    as far as the mirror can within its limits from `reference` (the loop on it), Noll 4 on held as well as
    it can be: a mirror whose tilt comes only with coma makes the coma too, and the loop is asked for what
    it can make rather than for a pure tilt it would not."""
    reference = loop.padded(reference)
    out = []
    for j, sign in PROBE_ORDER:
        pointing = reference[1:3].copy()
        pointing[j - 1] += sign * waves
        out.append(plan_change(loop, np.zeros(modes), modes, fine=reference[modes:], pointing=pointing).change)
    return out


def mount_probe_reach(loop: ClosedLoop) -> list[float]:
    """The waves of Noll 2 and 3 each way (PROBE_ORDER) the loop's tip/tilt mount can make from where it stands
    within its limits: what tilt_probes says of the mirror, for a loop whose mount holds the tilt."""
    return loop.tiptilt.reach_waves(loop.modal_fit_matrix(), probe_directions())


def shape_probes(
    loop: ClosedLoop, reference: np.ndarray, modes: int, waves: float, defocus_waves: float
) -> tuple[np.ndarray, np.ndarray]:
    """The shape registration's probes (shape_registration.py): reference changes (P, 4, N) making `waves` of
    Noll 6 and 5 each way (SHAPE_PROBE_ORDER) on planes at +`defocus_waves` and -`defocus_waves` of Z_4, as far
    as the mirror can within its limits from `reference` (the loop on it), the pointing and the other modes
    held; and the planes' defocus signs (P,)."""
    reference = loop.padded(reference)
    signs = np.array([1.0, -1.0])
    out = []
    for sign in signs:
        plane = []
        for j, probe_sign in SHAPE_PROBE_ORDER:
            change = np.zeros(modes)
            change[3] = sign * defocus_waves
            change[j] = probe_sign * waves
            plane.append(plan_change(loop, change, modes, fine=reference[modes:], pointing=reference[1:3]).change)
        out.append(plane)
    return np.array(out), signs


def coma_probes(loop: ClosedLoop, reference: np.ndarray, modes: int, waves: float) -> list[np.ndarray]:
    """The shape registration's in-focus coma probes: reference changes (Noll j = 1..N, waves) making `waves` of
    Noll 8 and 7 each way (COMA_PROBE_ORDER) as far as the mirror can within its limits from `reference`, the
    other modes held and the pointing free: a plate whose coma comes with tilt makes the tilt too, which only
    moves the spot."""
    reference = loop.padded(reference)
    out = []
    for j, sign in COMA_PROBE_ORDER:
        change = np.zeros(modes)
        change[j] = sign * waves
        out.append(plan_change(loop, change, modes, fine=reference[modes:]).change)
    return out


def shape_defocus(diversity) -> float:
    """The shape probes' defocus (waves of Z_4): the largest diversity plane's, which the mirror makes anyway."""
    return float(np.max(np.abs(np.asarray(diversity, float))))


def registration_shape_probes(
    loop: ClosedLoop, reference: np.ndarray, modes: int, diversity
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """The shape registration's coma probes (coma_probes), shape probes on the planes at +-shape_defocus and
    their defocus signs (shape_probes), SHAPE_PROBE_WAVES each: what the registration makes, and what the bench
    checks measure the stroke of."""
    comas = coma_probes(loop, reference, modes, SHAPE_PROBE_WAVES)
    shapes, signs = shape_probes(loop, reference, modes, SHAPE_PROBE_WAVES, shape_defocus(diversity))
    return comas, shapes, signs
