"""Measuring the interaction matrix: the procedure that pokes the mirror and reads the WFS.

Every electrode is poked push-pull, twice, on the mirror's "calibration" channel on top of whatever
the other channels hold; then (`modal_pokes`) every mirror mode of that matrix is poked again as a
mode.  The result is an immutable `Interaction`: the matrix (2S, E) px per volt and its noise.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from aoctl.core.progress import StepCallback, silent
from drivers.channels import MirrorChannels

from .wfs import Measurement

if TYPE_CHECKING:
    from .loop_settings import LoopSettings

# The modal pass (InteractionMeasurement._modal_pass): every mirror mode poked push-pull again as a
# mode, the weak ones (the most volts per slope) far harder than one electrode at a time can.  Zonally a free
# plate's tilt-like modes measured at 1.0-1.3x their noise (dropped), a 4x dimmer WFS lost 12 modes
# (docs/decisions.md, "The interaction matrix's weak modes")
PUSH_PULL = "interaction matrix: push-pull"  # the step the measurement reports
MODAL_POKE_SPOT_SHARE = 1.0  # no spot moved farther than this share of the farthest a zonal poke moved one
MODAL_POKE_FACTOR = 5.0  # no electrode moved farther than this many times poke_v


@dataclass(frozen=True)
class Interaction:
    """The interaction matrix (2S, E) px per volt and its noise: half the difference of its two passes."""

    matrix: np.ndarray
    noise: np.ndarray


class InteractionMeasurement:
    """Pokes through `channels`, reads slopes with `measure` (a WFS measurement after the mirror settled)."""

    def __init__(
        self, channels: MirrorChannels, measure: Callable[[], Measurement], n_subapertures: int, config: LoopSettings
    ) -> None:
        self.channels, self.measure, self.n_subapertures, self.config = channels, measure, n_subapertures, config

    def run(self, step_progress: StepCallback = silent) -> Interaction:
        """Push-pull pokes of each electrode on top of the current command: (2S, E) px per volt.

        Each electrode is poked push-pull twice in a row: the matrix is the mean of the two passes,
        and half their difference (`noise`, the same noise statistics as the mean, but
        no signal) tells which measured modes are real (control_matrix).  With `modal_pokes` the
        mirror modes of that matrix are then poked the same way (_modal_pass), and the matrix and its
        noise are what they measured.  `step_progress` (PUSH_PULL, done, total) after each electrode or mode."""
        c = self.config
        n = self.channels.mirror.n_electrodes
        total = 2 * n if c.modal_pokes else n
        always_valid = np.ones(2 * self.n_subapertures, bool)
        passes: list[list[np.ndarray]] = [[], []]
        for e in range(n):
            poke = np.zeros(n)
            poke[e] = c.poke_v
            for columns, column in zip(passes, self._push_pull(poke, always_valid), strict=True):
                columns.append(column / c.poke_v)
            step_progress(PUSH_PULL, e + 1, total)
        first, second = (np.stack(columns, axis=1) for columns in passes)
        if c.modal_pokes:
            first, second = self._modal_pass(first, second, always_valid, step_progress)
        # a subaperture dark or saturated in any poke's frame (a dim edge lenslet near min_flux_fraction
        # flickers) has zeros mixed into its rows: it is left out of the matrix, not half measured
        first[~always_valid], second[~always_valid] = 0.0, 0.0
        return Interaction((first + second) / 2, (first - second) / 2)

    def _push_pull(self, poke_volts: np.ndarray, always_valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Two push-pull measurements of `poke_volts` (E,) on top of the calibration channel: the slopes
        (2S,) per unit of the poke from each; subapertures invalid in any frame are cleared in always_valid."""
        c = self.config
        base = self.channels.get("calibration")

        def slopes() -> np.ndarray:
            s, v = self.measure().stacked()
            always_valid[:] &= v
            return s

        out = []
        try:
            for _ in range(2):
                diff = 0.0
                for sign in (1.0, -1.0):
                    self.channels.set("calibration", base + sign * poke_volts)
                    diff = diff + sign * np.mean([slopes() for _ in range(c.poke_averages)], axis=0)
                out.append(diff / 2)
        finally:
            self.channels.set("calibration", base)
        return out[0], out[1]

    def _modal_pass(
        self, first: np.ndarray, second: np.ndarray, always_valid: np.ndarray, step_progress: StepCallback = silent
    ) -> tuple[np.ndarray, np.ndarray]:
        """The two passes (2S, E) with every mirror mode measured again as a mode: each mode of their mean's SVD
        (volts v_i, unit norm) is poked at the largest amplitude that moves no spot farther than
        MODAL_POKE_SPOT_SHARE of the farthest a zonal poke moved one, no electrode farther than
        MODAL_POKE_FACTOR x poke_v, and keeps within the safety limits.  Along v_i the two measurements
        (zonal and modal, pass by pass) are then averaged with weights by their noise along v_i: a weak mode
        is what its hard modal poke measured, a strong one the mean of two alike."""
        c = self.config
        zonal = np.nan_to_num((first + second) / 2)
        first, second = np.nan_to_num(first), np.nan_to_num(second)
        n = zonal.shape[1]
        vt = np.linalg.svd(zonal, full_matrices=False)[2]
        reach_px = MODAL_POKE_SPOT_SHARE * float(np.abs(zonal).max()) * c.poke_v
        now = self.channels.total()
        for i, v in enumerate(vt):
            amplitude = min(
                reach_px / max(float(np.abs(zonal @ v).max()), 1e-12), MODAL_POKE_FACTOR * c.poke_v / np.abs(v).max()
            )
            while amplitude >= c.poke_v / 2 and self._beyond_limits(now, amplitude * v):
                amplitude *= 0.8  # near the limits: a smaller poke, never one beyond them
            if amplitude >= c.poke_v / 2:  # the loop above left it within the limits
                one, two = (r / amplitude for r in self._push_pull(amplitude * v, always_valid))
                zonal_one, zonal_two = first @ v, second @ v
                zonal_var = float(np.sum(((zonal_one - zonal_two) / 2) ** 2))
                modal_var = float(np.sum(((one - two) / 2) ** 2))
                w = zonal_var / max(zonal_var + modal_var, 1e-300)  # the modal measurement's weight
                # v_i orthonormal: replacing the response along v_i leaves every other mode's as it was
                first += np.outer(w * (one - zonal_one), v)
                second += np.outer(w * (two - zonal_two), v)
            step_progress(PUSH_PULL, n + i + 1, 2 * n)
        return first, second

    def _beyond_limits(self, now: np.ndarray, poke: np.ndarray) -> bool:
        mirror = self.channels.mirror
        return any(mirror.command_limits.violations(now + sign * poke, mirror.neighbours) for sign in (1, -1))
