"""How well a reconstruction explains its frames, and the warnings a user must see.

For the frame objective, per plane: chi2 per usable pixel (about 1 when the model explains
the frame down to its noise, with the noise measured in the frames or given), the
fraction of the frame's weighted variance left unexplained, and the fraction of the
model's light that falls outside the frame.  For the NCC objective: the mean NCC.

Thresholds, chosen on 30 draws of the paper protocol at 25 modes in 12-bit frames with
1e6 photons per plane (seed 11, not a benchmark set): converged fits had chi2 per pixel
0.92-1.03 and local minima 15-43, so 2 separates them with room on both sides.
Noiseless frames have no measurable noise and a chi2 without meaning; there a converged
fit leaves a fraction below 1e-4 unexplained (floor of the model's pupil sampling).
"""

from __future__ import annotations

from .lbfgs import Reconstruction

CHI2_GOOD = 2.0  # chi2 per usable pixel of a fit that explains the frame down to its noise
UNEXPLAINED_GOOD = 1e-4  # ... or the fraction of weighted variance left unexplained
OUTSIDE_WARN = 0.05  # warn when the model puts more than this fraction of a plane's light off the frame


def plane_quality(result: Reconstruction) -> list[dict] | None:
    """Per plane: chi2_per_pixel, unexplained, light_outside, flux, background; None for NCC fits."""
    fit = result.fit
    if fit is None:
        return None
    return [
        {
            "chi2_per_pixel": chi2 / max(pixels, 1.0),
            "unexplained": 1.0 - r2,
            "light_outside": 1.0 - inside,
            "flux": flux,
            "background": background,
        }
        for chi2, r2, inside, flux, background, pixels in zip(
            fit["chi2"], fit["r2"], fit["inside"], fit["flux"], fit["background"], fit["pixels"], strict=True
        )
    ]


def plane_matches(plane: dict) -> bool:
    return plane["chi2_per_pixel"] <= CHI2_GOOD or plane["unexplained"] <= UNEXPLAINED_GOOD


def matches(result: Reconstruction, n_planes: int, accept_ncc: float) -> bool:
    """Whether the fit explains its data: every plane (frames), or the mean NCC (amplitudes)."""
    planes = plane_quality(result)
    if planes is None:
        return -result.objective / n_planes >= accept_ncc
    return all(plane_matches(p) for p in planes)


def warnings(result: Reconstruction, diversity) -> list[str]:
    """One line per problem a user must know of (empty for a fit that explains its frames)."""
    planes = plane_quality(result)
    if planes is None:
        return []
    out = []
    for k, p in enumerate(planes):
        where = f"plane {k} (diversity {float(diversity[k]):+g})"
        if not plane_matches(p):
            out.append(
                f"{where}: poor match (chi2 {p['chi2_per_pixel']:.3g} per pixel, "
                f"{p['unexplained']:.1%} of the frame unexplained): the result may be a wrong solution"
            )
        if p["light_outside"] > OUTSIDE_WARN:
            out.append(f"{where}: the model puts {p['light_outside']:.0%} of its light outside the frame")
        if p["flux"] <= 0:
            out.append(f"{where}: the fitted flux is not positive: the frame does not show this spot")
    return out
