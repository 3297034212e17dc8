"""The Strehl ratio a calibration measures, with its uncertainty (one standard deviation).

The estimate is the in-focus plane's peak against the diffraction-limited peak, both per unit of
the flux in the frame (aoctl.core.optics.metrics.strehl_from_image): the peak from the short
frames, the flux with the long exposure's halo.  Its uncertainty adds, in quadrature:

- the frames' noise: the spread of each short frame's peak and of each long frame's flux, over
  sqrt(M) (photon and read noise, the beam's wander, the halo's quantisation; what M frames of
  one plane disagree on);
- the estimator's own systematic error, SYSTEMATIC_SHARE of the estimate;
- where the frames were resampled into the models' frame (a camera turned or at another scale):
  the registration's pixel scale, at which they were mapped (the estimate goes as its square, so
  twice its standard error, FocalRegistration.scale_uncertainty), and the interpolation's own
  RESAMPLED_SHARE of the estimate.  Frames mapped pixel for pixel keep the configured pixel
  scale, which the registration confirmed to within registration.SNAP_SCALE; the estimate is
  then the one at that scale.

Validated against repeated measurements on the simulated bench (bench/strehl_uncertainty.py,
BENCHMARKS.md "Strehl estimate and its uncertainty").  What it does not count: a configured pixel
scale that is wrong (with register_focal off, or within SNAP_SCALE of the registration's), and
light outside the frame beyond what the unaberrated spot loses there too.  The Strehl is the
spot's peak wherever it lies, as the simulated bench's truth is (sim/bench.py).
"""

from __future__ import annotations

import math

import numpy as np

from aoctl.core.estimate import StrehlEstimate
from aoctl.core.optics.imaging import PhaseDiversityModel
from aoctl.core.optics.metrics import interpolated_peak, strehl_from_image
from calibration.preprocess import background_level

from .calibration_result import Acquisition
from .frame_stack import BORDER_PX, aligned_saturated_mean, centroid_px, moved_onto
from .registration import FocalRegistration

# the estimator's own systematic error, as a share of the estimate: what the frames' noise leaves unexplained
# against the simulated bench's truth (shift-and-add of noisy centroids, the halo's quantisation): chosen on
# seeds 11-12 of bench/strehl_uncertainty.py, where 0.002 brought the RMS of error / uncertainty to 0.84-1.06
SYSTEMATIC_SHARE = 0.002
# the share of the estimate that Lanczos resampling into the models' frame moved it by, at most, on the
# simulated bench's near-perfect spot at 0.25 lambda F/D per pixel (turned 1.5 deg, shifted 0.25-0.5 px)
RESAMPLED_SHARE = 0.005


def _long_target(acq: Acquisition, focus: int, full_adu: float) -> np.ndarray:
    """Where the long frames go: onto the short frames' position, theirs clipped as a long exposure clips, so
    the centroids compare like with like (a halo blurred or moved by the beam's wander would count the
    core's light again beside the short frames' core, or miss it)."""
    short = acq.averaged[focus] - acq.backgrounds[focus]
    ratio = acq.long_exposure_s / acq.exposures_s[focus]
    return centroid_px(np.clip(short * ratio + background_level(acq.long_frames, BORDER_PX), None, full_adu))


def focus_parts(acq: Acquisition, focus: int, full_adu: float) -> tuple[np.ndarray, np.ndarray | None]:
    """The in-focus plane of `acq`, background off, in ADU at its exposure, and the mask of the pixels taken
    from the short frames (None without a long exposure): where a long exposure was taken, its unsaturated
    pixels (scaled), so the faint halo is measured; the short frames elsewhere."""
    short = acq.averaged[focus] - acq.backgrounds[focus]
    if acq.long_frames is None:
        return short, None
    long = acq.long_frames.astype(float)
    ratio = acq.long_exposure_s / acq.exposures_s[focus]
    background = background_level(long, BORDER_PX)
    mean, saturated = aligned_saturated_mean(long, full_adu, _long_target(acq, focus, full_adu))
    scaled = (mean - background) / ratio
    return np.where(saturated, short, scaled), saturated


def focus_image(acq: Acquisition, focus: int, full_adu: float) -> np.ndarray:
    """The in-focus plane of `acq` as the Strehl estimate and the report see it (focus_parts)."""
    return focus_parts(acq, focus, full_adu)[0]


def noise_share(acq: Acquisition, focus: int, full_adu: float) -> float | None:
    """The frames' share of the estimate's uncertainty: each short frame's continuous peak and each long
    frame's flux (or each short frame's, without a long exposure) spread over sqrt(M), in quadrature;
    None with one frame."""
    short = acq.frames[focus].astype(float)
    if len(short) < 2:
        return None
    image, from_short = focus_parts(acq, focus, full_adu)
    peaks = np.array([interpolated_peak(f - background_level(f, BORDER_PX))[0] for f in short])
    if acq.long_frames is None:
        fluxes = np.array([np.sum(f - background_level(f, BORDER_PX)) for f in short])
    else:
        ratio = acq.long_exposure_s / acq.exposures_s[focus]
        background = background_level(acq.long_frames, BORDER_PX)
        core = float(image[from_short].sum())
        moved = moved_onto(acq.long_frames, _long_target(acq, focus, full_adu))
        fluxes = np.array([np.sum((f - background)[~from_short]) / ratio + core for f in moved])

    def share(x: np.ndarray) -> float:
        return float(np.std(x, ddof=1) / abs(np.mean(x)) / math.sqrt(len(x)))

    return math.hypot(share(peaks), share(fluxes))


def estimate_strehl(
    acq: Acquisition,
    focus: int,
    full_adu: float,
    model: PhaseDiversityModel,
    registration: FocalRegistration | None = None,
    resampled: bool = False,
) -> StrehlEstimate:
    """The Strehl of `acq`'s in-focus plane and its uncertainty (the module's docstring): `registration`
    where the frames were mapped by one, `resampled` where that mapping interpolated."""
    value = strehl_from_image(focus_image(acq, focus, full_adu), model)
    noise = noise_share(acq, focus, full_adu)
    if noise is None:
        return StrehlEstimate(value=value)
    scale = 0.0  # mapped pixel for pixel, the frames keep the configured scale, which the registration confirmed
    if resampled and registration is not None and registration.scale_uncertainty is not None:
        scale = registration.scale_uncertainty  # resampled at the scale the registration measured
    share = math.sqrt(noise**2 + SYSTEMATIC_SHARE**2 + (2 * scale) ** 2 + (RESAMPLED_SHARE if resampled else 0.0) ** 2)
    return StrehlEstimate(value=value, uncertainty=abs(value) * share)
