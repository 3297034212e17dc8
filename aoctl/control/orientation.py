"""Is the focal camera mirrored or turned?  Asked of the calibration's own updates, with no registration.

Each update moves the WFS reference by u (Noll coefficients, waves) and the focal reconstruction then
changes by d.  A camera that sees the pupil as the WFS does gives d = u; one that sees it through an
orthogonal map M (mirrored, turned) gives d = T(M) u, with T(M) the map of the coefficients
(`coefficient_map`, exact).  So the map is estimated as the T of the mirrored and the turned cameras (every
5 degrees, flipped or not) that explains the updates' changes best, and a camera is suspected when
that map is far from the identity and explains the changes much better than the identity does.
Chosen on the simulated bench (docs/decisions.md); the registration (register_focal) measures the
map directly and is what the lab should use.
"""

from __future__ import annotations

from functools import cache

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from aoctl.core.optics.zernike import nm_to_noll, noll_to_nm

FIRST_MODE = 3  # Noll j = 4: tip and tilt say where the spot is, not how the camera sees it
STEP_DEG = 5.0
# suspected: the best map leaves under this share of the changes unexplained ...
EXPLAINED_LINE = 0.35
# ... and the identity at least this many times more
BETTER_FACTOR = 3.0


@cache
def coefficient_map(n_modes: int, flip_x: bool, rotation_deg: float) -> np.ndarray:
    """(n_modes, n_modes) T with c_camera = T c_pupil for a camera mirrored left-right (first) and turned by
    `rotation_deg`, as the simulated bench's camera sees the pupil (W(M^-1 r)).

    Each order's cos(m theta) and sin(m theta) pair turns by m times the angle, and mirroring sends theta
    to pi - theta: cos(m theta) takes (-1)^m, sin(m theta) -(-1)^m.  A pair cut by n_modes keeps its
    own diagonal term (the projection onto the modes there are)."""
    t = np.deg2rad(rotation_deg)
    out = np.zeros((n_modes, n_modes))
    for j in range(1, n_modes + 1):
        n, m = noll_to_nm(j)
        k = abs(m)
        sign = (1.0 if k % 2 == 0 else -1.0) if flip_x else 1.0
        c, s = np.cos(k * t), np.sin(k * t)
        if k == 0:
            out[j - 1, j - 1] = 1.0
            continue
        partner = nm_to_noll(n, -m)  # the same order's other angular mode
        if m > 0:  # cos(k theta) -> cos(k t) cos + sin(k t) sin, then mirrored
            diagonal, cross = sign * c, sign * s
        elif flip_x:  # sin(k theta) -> cos(k t) sin - sin(k t) cos, then mirrored
            diagonal, cross = -sign * c, sign * s
        else:
            diagonal, cross = c, -s
        out[j - 1, j - 1] = diagonal
        if partner <= n_modes:
            out[partner - 1, j - 1] = cross
    return out


class OrientationCheck(BaseModel):
    """How the focal reconstruction's changes map onto the updates that made them."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    flip_x: bool = Field(description="the best map mirrors left-right")
    rotation_deg: float = Field(description="... and turns by this (degrees)")
    unexplained: float = Field(description="share of the changes' energy the best map leaves unexplained")
    unexplained_identity: float = Field(description="... that the identity (a camera as configured) leaves")
    updates: int = Field(description="how many updates it was measured on")

    @property
    def suspected(self) -> bool:
        off = self.flip_x or abs(self.rotation_deg) > 2 * STEP_DEG
        return bool(
            off
            and self.unexplained < EXPLAINED_LINE
            and self.unexplained_identity > BETTER_FACTOR * max(self.unexplained, 1e-6)
        )

    def summary(self) -> str:
        turned = f"turned {self.rotation_deg:+.0f} deg" if self.rotation_deg else ""
        seen = " and ".join(x for x in ("mirrored left-right" if self.flip_x else "", turned) if x) or "as configured"
        return (
            f"the focal reconstruction changed as a camera {seen} would see the updates ({self.unexplained:.0%} "
            f"unexplained, {self.unexplained_identity:.0%} as configured, {self.updates} updates)"
        )


def check_orientation(updates: np.ndarray, changes: np.ndarray) -> OrientationCheck | None:
    """The best map from updates u (N, M) of the reference to changes d (N, M) of the reconstruction (Noll,
    waves); None without an update of any size in the modes from Noll 4."""
    u = np.asarray(updates, float)[:, FIRST_MODE:]
    d = np.asarray(changes, float)[:, FIRST_MODE:]
    energy = float(np.sum(d * d))
    if len(u) == 0 or energy <= 0 or not np.any(u):
        return None
    m = u.shape[1] + FIRST_MODE

    def unexplained(flip: bool, angle: float) -> float:
        t = coefficient_map(m, flip, angle)[FIRST_MODE:, FIRST_MODE:]
        r = d - u @ t.T
        return float(np.sum(r * r)) / energy

    candidates = [(f, a) for f in (False, True) for a in np.arange(-180.0, 180.0, STEP_DEG)]
    scores = [unexplained(f, float(a)) for f, a in candidates]
    best = int(np.argmin(scores))
    flip, angle = candidates[best]
    return OrientationCheck(
        flip_x=flip,
        rotation_deg=float(angle),
        unexplained=scores[best],
        unexplained_identity=unexplained(False, 0.0),
        updates=len(u),
    )
