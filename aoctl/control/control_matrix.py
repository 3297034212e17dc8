"""The control matrix: slopes (px) to volts, from the interaction matrix by a truncated SVD that keeps only
the mirror modes the measurement tells from its noise (zonal), or through the DM-to-Zernike matrix of the
corrected modes (modal).  Pure functions of the measured matrices and the loop settings."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .loop_settings import LoopSettings

# A measured mode is kept only above this multiple of the interaction matrix's noise along one mode: the
# plate's null pattern sits at 1.0 of it, its weakest real modes at 1.6-1.9 (the default bench, the
# tests' coarse lenslets), so 1.25 drops only what the WFS cannot tell from noise (docs/decisions.md)
NOISE_MARGIN = 1.25
# Modes dropped as within the noise are reported (noise_note) above this share of the largest singular value:
# a real mode lost to a noisy WFS; below it sit the plate's null patterns, measured at 0.005 with modal pokes
NOTABLE_MODE_SHARE = 0.05


@dataclass(frozen=True)
class ControlMatrix:
    """Slopes (2S,) px -> volts (E,); from the truncated SVD of the interaction matrix."""

    matrix: np.ndarray
    singular_values: np.ndarray
    modes_kept: int
    dropped: np.ndarray  # (E - modes_kept, E) the mirror modes (volts, orthonormal) the SVD drops
    controlled: np.ndarray | None = None  # modal control: slopes -> the modes it drives (None: all slopes)
    noise_floor: float = 0.0  # px/V: NOISE_MARGIN x the RMS over modes of the matrix's noise along each (0: unknown)
    dropped_for_noise: int = 0  # modes above NOTABLE_MODE_SHARE (and svd_threshold) dropped as within that noise


def truncated_pinv(matrix: np.ndarray, config: LoopSettings, noise: np.ndarray | None = None) -> ControlMatrix:
    """Pseudo-inverse keeping modes_kept singular values, or those above both svd_threshold x the largest
    and NOISE_MARGIN x the measurement noise along that mode (`noise`, same shape as `matrix`: |noise v|
    for the mode's volts v).  A mode the measurement cannot tell from its noise is never integrated: its
    volts would wind up on the noise, however small its optical effect."""
    u, s, vt = np.linalg.svd(matrix, full_matrices=False)
    along = np.zeros_like(s) if noise is None else np.linalg.norm(np.nan_to_num(noise) @ vt.T, axis=0)
    above = s >= config.svd_threshold * s[0]
    measured = s > NOISE_MARGIN * along
    keep = config.modes_kept or int(np.argmin(np.append(above & measured, False)))  # the leading run of both
    keep = min(keep, len(s))
    notable = int(np.sum(above & (s >= NOTABLE_MODE_SHARE * s[0])))
    inv = np.zeros_like(s)
    inv[:keep] = 1.0 / s[:keep]
    return ControlMatrix(
        (vt.T * inv) @ u.T,
        s,
        keep,
        vt[keep:],
        noise_floor=NOISE_MARGIN * float(np.sqrt(np.mean(along**2))),
        dropped_for_noise=max(notable - keep, 0),
    )


def control_matrix(
    interaction: np.ndarray,
    config: LoopSettings,
    modal_fit: np.ndarray | None = None,
    noise: np.ndarray | None = None,
) -> ControlMatrix:
    """Slopes (2S,) px -> volts (E,).

    zonal: the truncated pseudo-inverse of the interaction matrix.  modal: `modal_fit` (M, 2S)
    takes slopes to Noll coefficients j = 2..M+1 (a fit with more modes than are corrected, so
    the mirror's finer shapes do not alias into the corrected ones); the DM-to-Zernike matrix of
    the corrected modes j = 2..modal_modes is inverted, so the loop moves the mirror only as far
    as those modes need (least norm) and never winds up what it does not correct.
    `noise` (2S, E), the interaction matrix's measurement noise, sets the floor below which no
    mode is kept (truncated_pinv).
    """
    if config.control == "zonal" or modal_fit is None:
        return truncated_pinv(interaction, config, noise)
    corrected = modal_fit[: config.modal_modes - 1]  # rows j = 2..modal_modes
    dm_to_zernike = corrected @ interaction
    inverse = truncated_pinv(dm_to_zernike, config, None if noise is None else corrected @ np.nan_to_num(noise))
    return ControlMatrix(
        inverse.matrix @ corrected,
        inverse.singular_values,
        inverse.modes_kept,
        inverse.dropped,
        corrected,
        inverse.noise_floor,
        inverse.dropped_for_noise,
    )
