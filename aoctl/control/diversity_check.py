"""The phase diversity the mirror really makes at the focal camera, measured from the recorded planes.

The loop makes alpha Z_4 at the WFS; the focal camera sees it scaled if its pupil is not the
WFS's (a stop, a magnification), and nothing in the configuration says so.  The spot's second
moment is quadratic in the defocus added to a fixed wavefront:

    <r^2>(alpha) = A + B alpha + C alpha^2,   C proportional to (the real defocus per alpha)^2,

so the symmetric second difference of the planes at -alpha, 0, +alpha gives C with the fixed
aberration's terms cancelled.  Compared with the same statistic of the model's planes (rendered
for the current estimate at the configured diversity: same frame, pixels and truncation), it
gives the ratio of the real diversity to the configured one.
"""

from __future__ import annotations

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from aoctl.core.optics.imaging import PhaseDiversityModel

# Warn when the measured diversity differs from the configured one by more than this share.  Not
# tuned: the measurement scatters by 0.5-1 % between runs on the simulated benches (BENCHMARKS.md)
DIVERSITY_TOLERANCE = 0.05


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


def second_moments(images: np.ndarray) -> np.ndarray:
    """Second moments (K,) px^2 about each image's own centroid of background-free images (K, H, W)."""
    img = np.asarray(images, float)
    h, w = img.shape[-2:]
    yy, xx = np.mgrid[0:h, 0:w]
    flux = img.sum(axis=(-2, -1))
    if np.any(flux <= 0):
        raise ValueError("a plane has no light above its background")
    cy = (img * yy).sum(axis=(-2, -1)) / flux
    cx = (img * xx).sum(axis=(-2, -1)) / flux
    r2 = (yy[None] - cy[:, None, None]) ** 2 + (xx[None] - cx[:, None, None]) ** 2
    return (img * r2).sum(axis=(-2, -1)) / flux


def symmetric_planes(diversity: np.ndarray) -> tuple[int, int, int] | None:
    """Indices (minus, zero, plus) of planes at -a, 0, +a in `diversity` (waves), or None."""
    d = np.asarray(diversity, float)
    zero = np.flatnonzero(np.isclose(d, 0.0))
    for i, a in enumerate(d):
        j = np.flatnonzero(np.isclose(d, -a))
        if a > 0 and len(zero) and len(j):
            return int(j[0]), int(zero[0]), i
    return None


def measure_diversity(
    images: np.ndarray, diversity: np.ndarray, estimate: np.ndarray, model: PhaseDiversityModel
) -> DiversityCheck | None:
    """The real diversity over the configured one from background-free planes (K, H, W) taken at
    `diversity` (waves of Z_4), against the model's planes for `estimate` (Noll, waves); None without
    planes at -a, 0, +a."""
    planes = symmetric_planes(diversity)
    if planes is None:
        return None
    minus, zero, plus = planes
    d = np.asarray(diversity, float)[[minus, zero, plus]]
    c = np.zeros((1, model.n_modes))
    given = np.asarray(estimate, float)[: model.n_modes]
    c[0, : len(given)] = given
    with torch.no_grad():
        rendered = model.intensity(c, d)[0].double().cpu().numpy()
    m_data = second_moments(np.asarray(images, float)[[minus, zero, plus]])
    m_model = second_moments(rendered)
    curvature = lambda m: m[0] + m[2] - 2 * m[1]  # noqa: E731 - 2 C a^2
    ratio = curvature(m_data) / curvature(m_model)
    if not ratio > 0:
        raise ValueError("the defocused planes are no wider than the focused one: no diversity seen")
    return DiversityCheck(scale=float(np.sqrt(ratio)), configured_waves=float(d[2]))
