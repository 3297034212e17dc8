"""How well a reconstruction explains its frames, and the warnings a user must see.

For the frame objective, per plane: chi2 per usable pixel (about 1 when the model explains
the frame down to its noise, with the noise measured in the frames or given), the
fraction of the frame's weighted variance left unexplained, and the fraction of the
model's light that falls outside the frame.  For the NCC objective: the mean NCC.

The noise alone leaves N / V unexplained (chi2 = N for N usable pixels when the weights are
1 / variance), so the fraction of the frame's signal (its variance V - N beyond the noise)
that the model fails to explain is excess = (chi2 - N) / (V - N).  A plane whose excess is
over 20 % is a poor match: a wrong solution, where the hybrid method tries its fallback
starts.  One whose chi2 per pixel is over 2 with an excess over 0.1 % is explained well,
but not down to its noise: the optics differ from the model (the diversity the mirror
really makes, modes beyond the model's, the camera's pixels), worth knowing but no wrong
answer.  Between them, over 0.3 % (`EXCESS_SEARCH`) at a chi2 over 1.2 per pixel
(`CHI2_SEARCH`), the hybrid searches on, and a fit still there after its stages is not
`matched`: on clean frames at 100 modes the wrong minima of the search leave 0.8-7 %
unexplained, under the 20 % line, and the user is told it may be one.

Chosen on protocol draws at 25 modes in 12-bit frames (seed 11, not a benchmark set; the
spots moved by up to 7 px): with 1e5 and 1e6 photons per plane converged fits had an
excess under 0.012 and local minima 0.25-0.91; with 1e4 photons converged fits (residual
under 0.025 waves) reached 0.19 and wrong ones started at 0.24; the simulated bench's own
calibration (averaged frames, mirror-made diversity, seeds 0-9 of
bench/calibration_protocol.py) reached an excess of 0.184 on the first iteration of its
hardest seeds (chi2 up to 4e3 per pixel: 0.4-0.6 waves with content beyond the model's 25
modes and 7 % of the light off the frame) with answers that then raised the Strehl from
0.29 to 0.92: so the line is drawn at 0.2, and a poor match names both causes.  A
fraction of the whole frame's variance instead of its signal's would hide every wrong
solution at 1e4 photons under the noise.
"""

from __future__ import annotations

import numpy as np

from .lbfgs import Reconstruction

CHI2_GOOD = 2.0  # chi2 per usable pixel of a fit that explains the frame down to its noise
EXCESS_WRONG = 0.2  # unexplained fraction of the signal above which a fit is a wrong solution
EXCESS_MISMATCH = 1e-3  # ... above which (with chi2 over CHI2_GOOD) the optics differ from the model
# ... above which a fit may be a local minimum of the search: the hybrid searches on (its escalation
# line) and a fit still above it is not `matched`.  Chosen in docs/decisions.md (issue 35): noiseless
# 100-mode frames, converged fits 0 and wrong ones 0.008-0.07; 12-bit 1e6-photon frames, converged
# fits up to 0.0014 at 25 modes and 0.0007 at 100, wrong ones 0.013-0.074 (chi2 1.5-3.3 per pixel).
EXCESS_SEARCH = 3e-3
# ... unless the plane's chi2 per pixel is under this: 8-bit 1e5-photon frames leave 0.2-0.8 % of their
# faint signal unexplained at chi2 1.006-1.027 per pixel when converged; the wrong fits above reach 1.47.
CHI2_SEARCH = 1.2
OUTSIDE_WARN = 0.05  # warn when the model puts more than this fraction of a plane's light off the frame
# NCC fits (amplitudes): warn below this mean NCC over the planes.  The hybrid escalates below 0.995
# (HybridOptions.accept_ncc); a fit that ends below 0.99 after its stages has not matched its data.
NCC_WARN = 0.99
NCC_ACCEPT = 0.995  # ... and a fit under this mean NCC is not `matched`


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


def excess(plane: dict) -> float:
    """The fraction of the plane's signal (its variance beyond the noise) the model fails to explain.

    With c = chi2 / N and u = chi2 / V: (chi2 - N) / (V - N) = (1 - 1/c) / (1/u - 1/c);
    0 where the fit is within the noise or the plane shows no signal above it.
    """
    c, u = plane["chi2_per_pixel"], plane["unexplained"]
    if c <= 1.0 or u <= 0.0:
        return 0.0
    signal = 1.0 / u - 1.0 / c
    return (1.0 - 1.0 / c) / signal if signal > 0 else 0.0


def plane_matches(plane: dict, excess_line: float = EXCESS_WRONG, chi2_line: float = 0.0) -> bool:
    """Within `excess_line`, or explained down to `chi2_line` per pixel whatever its excess."""
    return excess(plane) <= excess_line or plane["chi2_per_pixel"] <= chi2_line


def matches(
    result: Reconstruction, n_planes: int, accept_ncc: float, excess_line: float = EXCESS_WRONG, chi2_line: float = 0.0
) -> bool:
    """Whether the fit explains its data: every plane within the lines of `plane_matches` (frames), or the
    mean NCC (amplitudes)."""
    planes = plane_quality(result)
    if planes is None:
        return -result.objective / n_planes >= accept_ncc
    return all(plane_matches(p, excess_line, chi2_line) for p in planes)


def matched(result: Reconstruction, n_planes: int) -> bool | None:
    """Whether the search found a fit that explains its data down to the search's line (`EXCESS_SEARCH`; the
    hybrid's NCC line for amplitudes); None where nothing was fitted (the network alone)."""
    if result.fit is None and not np.isfinite(result.objective):
        return None
    return matches(result, n_planes, NCC_ACCEPT, EXCESS_SEARCH, CHI2_SEARCH)


def warnings(result: Reconstruction, diversity) -> list[str]:
    """One line per problem a user must know of (empty for a fit that explains its frames)."""
    planes = plane_quality(result)
    if planes is None:
        ncc = -result.objective / len(diversity)  # NaN for the network alone: nothing fitted, nothing said
        if ncc < NCC_WARN:
            return [
                f"poor match (mean NCC {ncc:.4f} over the planes, under {NCC_WARN}): a wrong solution, "
                "or data unlike the model"
            ]
        return []
    out = []
    for k, p in enumerate(planes):
        where = f"plane {k} (diversity {float(diversity[k]):+g})"
        if not plane_matches(p):
            out.append(
                f"{where}: poor match ({excess(p):.1%} of the frame's signal unexplained, "
                f"chi2 {p['chi2_per_pixel']:.3g} per pixel): a wrong solution, or optics unlike the model"
            )
        elif not plane_matches(p, EXCESS_SEARCH, CHI2_SEARCH):
            out.append(
                f"{where}: {excess(p):.1%} of the frame's signal unexplained (chi2 {p['chi2_per_pixel']:.3g} "
                "per pixel) after the search: possibly a local minimum (a wrong answer), or optics unlike the model"
            )
        elif p["chi2_per_pixel"] > CHI2_GOOD and excess(p) > EXCESS_MISMATCH:
            out.append(
                f"{where}: {excess(p):.1%} of the frame's signal unexplained (chi2 "
                f"{p['chi2_per_pixel']:.3g} per pixel): the optics differ from the model"
            )
        if p["light_outside"] > OUTSIDE_WARN:
            out.append(f"{where}: the model puts {p['light_outside']:.0%} of its light outside the frame")
        if p["flux"] <= 0:
            out.append(f"{where}: the fitted flux is not positive: the frame does not show this spot")
    return out
