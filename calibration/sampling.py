"""The model pupil sampling an answer needs: its phase must not change by half a wave between samples.

A model pupil of N samples across renders a wavefront W (waves) faithfully only where W changes
by well under half a wave from one sample to the next; beyond that the sampled field aliases
and the model's frames, and so its optimum, move away from the truth.  The protocol's strongest
100-mode inputs (about 1 wave RMS) change by up to 0.46 waves per sample over 1 % of a
256-sample pupil, at the rim, and there L-BFGS started at the truth, pointing included, ends at
efficiency 0.96-0.98 (docs/decisions.md).  So an answer is refined on a finer model where the
99th percentile of its phase slope over the pupil exceeds `SLOPE_LINE_WAVES` per sample, a
line drawn under the two such inputs of tuning seed 2040 (0.44 and 0.45).
"""

from __future__ import annotations

import math

import numpy as np

from aoctl.core.optics.pupil import Pupil

SLOPE_LINE_WAVES = 0.4  # waves per pupil sample, 99th percentile over the pupil
SLOPE_PERCENTILE = 99.0
SAMPLING_STEP = 64  # finer samplings are multiples of this, for the FFTs' and the caches' sake


def phase_slope(wavefront: np.ndarray, pupil: Pupil, percentile: float = SLOPE_PERCENTILE) -> np.ndarray:
    """The `percentile` of |grad W| over the pupil, waves per sample, for wavefront maps (..., N, N) in
    waves on `pupil`'s grid (`Pupil.wavefront`, `PhaseDiversityModel.wavefront`); one value per map."""
    gy, gx = np.gradient(np.asarray(wavefront, float), axis=(-2, -1))
    # central differences only where both neighbours on each axis lie wholly inside the aperture
    full = pupil.aperture >= 1.0
    interior = full.copy()
    for axis in (0, 1):
        for step in (1, -1):
            interior &= np.roll(full, step, axis=axis)
    return np.percentile(np.hypot(gx, gy)[..., interior], percentile, axis=-1)


def needed_sampling(slope: float, n_pixels: int, line_waves: float = SLOPE_LINE_WAVES, most: int | None = None) -> int:
    """Pupil samples across at which a phase slope of `slope` waves per sample at `n_pixels` falls to
    `line_waves` per sample.

    `n_pixels` itself where it already does; else the next multiple of SAMPLING_STEP above it
    that does (the slope per sample scales as 1 / N), at most `most` (default 2 N).
    """
    if slope <= line_waves:
        return n_pixels
    wanted = SAMPLING_STEP * math.ceil(n_pixels * slope / line_waves / SAMPLING_STEP)
    return int(min(wanted, most if most is not None else 2 * n_pixels))
