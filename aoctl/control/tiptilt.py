"""The tip/tilt servo: a lab's tip/tilt mount (drivers/tiptilt.py) takes the beam's tip and tilt off the mirror.

Its interaction (2S, 2) px per urad is measured push-pull through the WFS like the mirror's, so the
mount's units, its axes' turn and its gain are measured, not configured.  In the loop
(aoctl/control/loop.py) each step's slope error goes first to the mount, by least squares on that
interaction; the mirror's control sees the slopes with the mount's two directions projected out, so
the mirror neither chases tilt nor avoids making it: a bimorph whose coma comes with tilt makes its
coma and the mount takes the tilt away.  The reference's tip/tilt is then the mount's to hold.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from drivers.tiptilt import TipTiltLimits, TipTiltMount, reach


class TipTiltServoSettings(BaseModel):
    """config.toml [tiptilt]: the servo's part (the driver's is beside it)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    gain: float = Field(0.5, gt=0, le=1.0, description="integrator gain per loop step")
    poke_urad: float = Field(
        25.0, gt=0, description="push-pull amplitude of the mount's interaction measurement, urad of each axis"
    )
    poke_averages: int = Field(2, ge=1, le=100, description="WFS frames averaged per poke")


class TipTiltSummary(BaseModel):
    """The mount as a run leaves it (result.json)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    position_urad: tuple[float, float] = Field(description="where the mount stands, urad (x, y)")
    limits_urad: tuple[tuple[float, float], tuple[float, float]] = Field(description="x and y ranges, urad")
    measured: bool = Field(description="its interaction was measured: it held the tilt (else the mirror did)")
    saturations: int = Field(description="loop steps whose mount position was clipped at its limits")

    def line(self) -> str:
        x, y = self.position_urad
        if not self.measured:
            return "tip/tilt mount: not measured, the mirror held the pointing"
        return (
            f"tip/tilt mount held the pointing: at ({x:.1f}, {y:.1f}) urad, {self.saturations} steps clipped at "
            "its limits"
        )


class TipTiltServo:
    """The mount, its measured interaction and its share of each loop step."""

    def __init__(self, mount: TipTiltMount, settings: TipTiltServoSettings | None = None) -> None:
        self.mount = mount
        self.settings = settings or TipTiltServoSettings()
        self.interaction: np.ndarray | None = None  # (2S, 2) px per urad, rows of invalid subapertures 0
        self._solve: np.ndarray | None = None  # (2, 2S) slopes -> urad, least squares on the interaction
        self.saturations = 0  # steps whose position was clipped at the mount's limits

    @property
    def limits(self) -> TipTiltLimits:
        return self.mount.limits

    def measure_interaction(self, slopes: Callable[[], tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """Push-pull each axis by poke_urad about where the mount stands (inside its limits), reading
        `slopes()` -> (slopes (2S,) px, valid (2S,)) after the mount settled: (2S, 2) px per urad.  The
        mount is back where it was after, also on failure."""
        s = self.settings
        start = self.mount.position()
        columns = []
        always_valid: np.ndarray | None = None
        try:
            for axis in range(2):
                step = np.zeros(2)
                step[axis] = s.poke_urad
                diff = 0.0
                for sign in (1.0, -1.0):
                    self.mount.move_to(start + sign * step)
                    for _ in range(s.poke_averages):
                        values, valid = slopes()
                        always_valid = valid.copy() if always_valid is None else always_valid & valid
                        diff = diff + sign * values / s.poke_averages
                columns.append(diff / (2 * s.poke_urad))
        finally:
            self.mount.move_to(start)
        d = np.stack(columns, axis=1)
        d[~always_valid] = 0.0
        self.set_interaction(d)
        return d

    def set_interaction(self, interaction: np.ndarray) -> None:
        d = np.asarray(interaction, float)
        if d.ndim != 2 or d.shape[1] != 2 or not np.all(np.isfinite(d)):
            raise ValueError("a tip/tilt interaction matrix is (2S, 2) finite px per urad")
        s = np.linalg.svd(d, compute_uv=False)
        if not s[-1] > 1e-6 * max(s[0], 1e-300):
            raise ValueError("the tip/tilt mount's two axes moved the WFS spots alike (or not at all)")
        self.interaction, self._solve = d, np.linalg.pinv(d)

    def project_out(self, slopes: np.ndarray) -> np.ndarray:
        """(2S, ...) slopes with what the mount can make taken out: what the mirror is left with."""
        return slopes - self.interaction @ (self._solve @ slopes)

    def step(self, error: np.ndarray) -> None:
        """One integrator step on the slope error (2S,) px (measured - reference): the mount moves to take
        out what of it its axes make, clipped to its limits.  The integrator's state is the position last
        commanded, as the mirror's is its command: no read of the mount on the loop's path."""
        last = self.mount.last_position
        now = self.mount.position() if last is None else last
        wanted = now - self.settings.gain * (self._solve @ error)
        allowed = self.limits.clip(wanted)
        if not np.allclose(allowed, wanted):
            self.saturations += 1
        self.mount.move_to(allowed)

    def tilt_per_urad(self, fit: np.ndarray) -> np.ndarray:
        """(2, 2) Noll 2, 3 waves per urad of each axis, from `fit` (M, 2S) slopes -> Noll 2.. (the loop's
        modal_fit_matrix)."""
        return fit[:2] @ self.interaction

    def reach_waves(self, fit: np.ndarray, directions: list[np.ndarray]) -> list[float]:
        """For each Noll 2/3 direction (2,) waves (unit), how many waves the mount can make along it from
        where it stands, within its limits."""
        urad = np.linalg.inv(self.tilt_per_urad(fit))
        here = self.mount.position()
        return [reach(self.limits, here, urad @ np.asarray(d, float)) for d in directions]

    def summary(self) -> TipTiltSummary:
        p = self.mount.position()
        return TipTiltSummary(
            position_urad=(float(p[0]), float(p[1])),
            limits_urad=(self.limits.x_urad, self.limits.y_urad),
            measured=self.interaction is not None,
            saturations=self.saturations,
        )

    def memory_status(self) -> dict:
        """What the servo knows without asking the mount (the daemon's status never waits on a device)."""
        last = self.mount.last_position
        return {
            "measured": self.interaction is not None,
            "position_urad": None if last is None else [float(last[0]), float(last[1])],
            "moves": self.mount.moves,
            "saturations": self.saturations,
            "limits_urad": {"x": list(self.limits.x_urad), "y": list(self.limits.y_urad)},
        }
