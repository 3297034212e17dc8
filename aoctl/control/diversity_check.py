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

    @property
    def within_tolerance(self) -> bool:
        return abs(self.scale - 1.0) <= DIVERSITY_TOLERANCE

    def summary(self) -> str:
        return f"diversity at the focal camera {self.scale:.3f} x the configured +-{self.configured_waves:g} waves" + (
            "" if self.within_tolerance else f" (more than {DIVERSITY_TOLERANCE:.0%} off)"
        )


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
