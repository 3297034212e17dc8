"""The phase diversity the mirror really makes at the focal camera, measured from the recorded planes.

The loop makes alpha Z_4 at the WFS; the focal camera sees it scaled if its pupil is not the
WFS's (a stop, a magnification), and nothing in the configuration says so.  The spot's second
moment is quadratic in the defocus added to a fixed wavefront:

    <r^2>(alpha) = A + B alpha + C alpha^2,   C proportional to (the real defocus per alpha)^2,

so the symmetric second difference of the planes at -alpha, 0, +alpha gives C with the fixed
aberration's terms cancelled.  The model's planes, rendered for the current estimate at the
configured diversity scaled by s (same frame, pixels and statistic), give the same difference as a
function of s; the s at which it matches the data's is the real diversity over the configured one.

The moments are taken within a smooth window about each spot, less the window's own mean r^2
(`offset_free_moments`): a constant left in the frame by the background estimate then adds nothing.
Plain moments of the whole frame weigh every pixel by r^2, and on 12-bit camera frames the median
background's rounding alone moved the measured diversity by -30 to +15 % (docs/decisions.md).
"""

from __future__ import annotations

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from aoctl.core.optics.imaging import PhaseDiversityModel
from calibration.preprocess import border_pixels

from .frame_stack import BORDER_PX

# Warn when the measured diversity differs from the configured one by more than this share.  Not
# tuned: the measurement scatters by 0.5-1 % between runs on the simulated benches (BENCHMARKS.md)
DIVERSITY_TOLERANCE = 0.05
# Measure only on planes the estimate explains: with more than this share of a plane's signal unexplained the
# reading is off either way (0.897-0.944 x on a 100-mode aberration fitted with 25 or 50 modes, 1.044 x behind a
# 0.9 stop: fits of 9-35 %); converged fits (0.1-1.5 %) read within 1.5 %.  Chosen on those runs (docs/decisions.md)
DIVERSITY_FIT_LINE = 0.05


class DiversityCheck(BaseModel):
    """The measured diversity against the configured one."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    scale: float = Field(description="the real diversity over the configured one (1: as configured)")
    configured_waves: float = Field(description="the configured diversity, waves of Z_4 (the planes' +-)")
    wfs_scale: float | None = Field(
        None,
        description="the diversity the WFS saw the mirror make over the configured one (None: not measured): "
        "what tells a mirror that did not make the planes from a focal path that sees them scaled",
    )

    @property
    def within_tolerance(self) -> bool:
        return abs(self.scale - 1.0) <= DIVERSITY_TOLERANCE

    @property
    def made_by_mirror(self) -> bool:
        """The WFS saw the mirror make the configured diversity (True where it was not measured)."""
        return self.wfs_scale is None or abs(self.wfs_scale - 1.0) <= DIVERSITY_TOLERANCE

    @property
    def relative(self) -> float:
        """What the focal camera saw over what the WFS saw made (the scale alone where the WFS's is unknown)."""
        return self.scale if self.wfs_scale is None else self.scale / self.wfs_scale

    @property
    def focal_path_off(self) -> bool:
        """The focal camera sees the mirror's defocus scaled against the WFS: a relay magnification or a stop."""
        return abs(self.relative - 1.0) > DIVERSITY_TOLERANCE

    def summary(self) -> str:
        at_wfs = "" if self.wfs_scale is None else f", {self.wfs_scale:.3f} x at the WFS"
        return (
            f"diversity at the focal camera {self.scale:.3f} x the configured +-{self.configured_waves:g} waves{at_wfs}"
            + ("" if self.within_tolerance else f" (more than {DIVERSITY_TOLERANCE:.0%} off)")
        )


def focal_path_advice(check: DiversityCheck, coupled_share: float | None, coupled_limit: float) -> str:
    """What to check where the focal camera sees the mirror's defocus scaled against the WFS (`focal_path_off`):
    the registration's pixel scale where its probes carried coma (`coupled_share` above `coupled_limit`, waves
    per wave of tilt: the frames are resampled through that scale, which scales the measured diversity
    alike), else the focal path's relay optics."""
    seen = f"the focal camera sees {check.relative:.3f} x the defocus the WFS saw made"
    if coupled_share is not None and coupled_share > coupled_limit:
        return (
            f"{seen}, measured through the registered pixel scale, and the registration's probes carried "
            f"{coupled_share:.2f} waves of coma per wave of tilt, which moves the spot more than the tilt alone: that "
            "scale is the likelier cause. Set calibration.pixel_scale from the focal path's optics and "
            "register_focal = false, then see whether this stays"
        )
    return (
        f"{seen}, so its pupil is not the WFS's view of the mirror (a relay magnification or a stop); the "
        "registered pixel scale is off by about as much, and the reconstruction assumes the configured "
        "diversity: check the focal path's relay optics"
    )


def wfs_scale(wfs_defocus: np.ndarray | None, diversity: np.ndarray) -> float | None:
    """The diversity the WFS saw made (its Noll 4 on the planes at -a and +a, waves) over the configured
    one; None without those planes or a measurement."""
    planes = symmetric_planes(diversity)
    if wfs_defocus is None or planes is None or len(wfs_defocus) != len(diversity):
        return None
    minus, _, plus = planes
    d = np.asarray(diversity, float)
    return float((wfs_defocus[plus] - wfs_defocus[minus]) / (d[plus] - d[minus]))


def symmetric_planes(diversity: np.ndarray) -> tuple[int, int, int] | None:
    """Indices (minus, zero, plus) of planes at -a, 0, +a in `diversity` (waves), or None."""
    d = np.asarray(diversity, float)
    zero = np.flatnonzero(np.isclose(d, 0.0))
    for i, a in enumerate(d):
        j = np.flatnonzero(np.isclose(d, -a))
        if a > 0 and len(zero) and len(j):
            return int(j[0]), int(zero[0]), i
    return None


# The moments' window: a super-Gaussian exp(-(r/R)^4 / 2) with R this many lambda/D beyond the geometric radius
# of the largest diversity plane (2 x the defocus's largest slope), within the frame.  Not tuned
WINDOW_MARGIN_LAMBDA_D = 4.0
CENTRE_PASSES = 3  # the window's centre: the windowed centroid, found again this many times from the brightest pixel
SCALES = np.linspace(0.4, 1.8, 29)  # the diversity scales the model is rendered at to match the data's


def window_radius_px(
    diversity_waves: float, pixel_scale: float, shape: tuple[int, int], margin_lambda_d: float = WINDOW_MARGIN_LAMBDA_D
) -> float:
    """R (px) of the moments' window for planes at +-`diversity_waves` of Z_4: their geometric spot radius
    (a wave of Z_4 slopes by up to 4 sqrt(3) waves per pupil radius: 2 lambda/D each) plus the margin
    (lambda/D), within the frame."""
    geometric = 2 * 4 * np.sqrt(3) * abs(diversity_waves)
    return min((geometric + margin_lambda_d) / pixel_scale, min(shape) / 2)


def border_mean(image: np.ndarray, border: int = BORDER_PX) -> float:
    """The mean of a frame's outer `border` pixels: unbiased for integer camera data, where a median (the
    background_level the calibration takes off) rounds by up to half a count."""
    return float(np.mean(border_pixels(np.asarray(image, float), border)))


def window(yy: np.ndarray, xx: np.ndarray, cy: float, cx: float, radius_px: float) -> np.ndarray:
    """The moments' super-Gaussian window exp(-(r/R)^4 / 2) about (cy, cx) on the pixel grid (yy, xx)."""
    return np.exp(-0.5 * (((yy - cy) ** 2 + (xx - cx) ** 2) / radius_px**2) ** 2)


def windowed_centroid(
    f: np.ndarray, yy: np.ndarray, xx: np.ndarray, radius_px: float, passes: int, what: str
) -> tuple[float, float]:
    """(row, col) px of a background-free image's spot: the centroid within `window`, found `passes` times
    from the brightest pixel.  ValueError naming `what` when there is no light in the window."""
    cy, cx = np.unravel_index(np.argmax(f), f.shape)
    for _ in range(passes):
        wt = window(yy, xx, cy, cx, radius_px)
        flux = float((wt * f).sum())
        if not flux > 0:
            raise ValueError(f"{what} has no light above its background")
        cy, cx = float((wt * f * yy).sum()) / flux, float((wt * f * xx).sum()) / flux
    return float(cy), float(cx)


def offset_free_moments(images: np.ndarray, radius_px: float) -> np.ndarray:
    """(K,) px^2: sum w (r^2 - k) I / sum w I for each image (K, H, W), r from the spot's windowed centroid,
    w = exp(-(r/R)^4 / 2), k = sum w r^2 / sum w, so that a constant added to an image changes only the
    denominator, whose flux is taken less the frame's border mean.  ValueError when a plane has no light in
    its window."""
    img = np.asarray(images, float)
    h, w = img.shape[-2:]
    yy, xx = np.mgrid[0:h, 0:w]
    out = np.empty(len(img))
    for k, f in enumerate(img):
        f = f - border_mean(f)  # for the flux below; the model's planes take the same, their halo included
        cy, cx = windowed_centroid(f, yy, xx, radius_px, CENTRE_PASSES, "a plane")
        r2 = (yy - cy) ** 2 + (xx - cx) ** 2
        wt = window(yy, xx, cy, cx, radius_px)
        level = float((wt * r2).sum() / wt.sum())
        out[k] = float((wt * (r2 - level) * f).sum()) / float((wt * f).sum())
    return out


def measure_diversity(
    images: np.ndarray, diversity: np.ndarray, estimate: np.ndarray, model: PhaseDiversityModel
) -> DiversityCheck | None:
    """The real diversity over the configured one from background-free planes (K, H, W) taken at
    `diversity` (waves of Z_4), against the model's planes for `estimate` (Noll, waves) at that diversity
    scaled by each of SCALES; None without planes at -a, 0, +a."""
    planes = symmetric_planes(diversity)
    if planes is None:
        return None
    minus, zero, plus = planes
    d = np.asarray(diversity, float)[[minus, zero, plus]]
    c = np.zeros((1, model.n_modes))
    given = np.asarray(estimate, float)[: model.n_modes]
    c[0, : len(given)] = given
    data = np.asarray(images, float)[[minus, zero, plus]]
    radius = window_radius_px(float(SCALES[-1] * d[2]), model.pixel_scale, data.shape[-2:])
    curvature = lambda m: m[0] + m[2] - 2 * m[1]  # noqa: E731 - 2 C a^2
    seen = curvature(offset_free_moments(data, radius))
    if not seen > 0:
        raise ValueError("the defocused planes are no wider than the focused one: no diversity seen")
    with torch.no_grad():
        rendered = [model.intensity(c, s * d)[0].double().cpu().numpy() for s in SCALES]
    made = np.array([curvature(offset_free_moments(r, radius)) for r in rendered])
    rising = np.all(np.diff(made) > 0)
    if rising and made[0] <= seen <= made[-1]:
        scale = float(np.interp(seen, made, SCALES))
    else:  # beyond the rendered range (or a model whose statistic does not rise): the quadratic law from 1
        scale = float(np.sqrt(seen / np.interp(1.0, SCALES, made)))
    return DiversityCheck(scale=scale, configured_waves=float(d[2]))
