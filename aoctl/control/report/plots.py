"""The report's figures (matplotlib): Strehl per iteration, focal images, reference and estimates as maps.

Axes follow docs/conventions.md: images and maps are drawn with +y up (row index along +y), focal
coordinates in lambda F/D from the optical axis, pupil coordinates in pupil radii.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from aoctl.core.optics.metrics import wavefront_rms

from ..wfs import modes_to_map
from .record import RunRecord

CROP_PX = 16  # focal panels show +-16 px about the optical axis (+-4 lambda F/D at the default 0.25)
MAP_PX = 64  # pupil maps' sampling
COLUMNS = 4  # panels per row


def _grid(n: int, size: float) -> tuple[Figure, list]:
    cols = min(COLUMNS, n)
    rows = -(-n // cols)
    fig = Figure(figsize=(size * cols + 1.2, size * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel().tolist()
    for a in axes[n:]:
        a.set_axis_off()
    return fig, axes[:n]


def _mark_iterations(a, record: RunRecord) -> None:
    """Estimated and true Strehl per iteration, the fitting limit, the best and the rejected iterations, and
    the final measurement (at x = last iteration + 1)."""
    r = record.result
    its = [0] + [i.iteration for i in r.iterations]
    sigma = [r.initial_strehl_uncertainty] + [i.strehl_uncertainty for i in r.iterations]
    a.errorbar(its, [r.initial_strehl] + [i.strehl for i in r.iterations], yerr=[s or 0.0 for s in sigma], fmt="o-",
               capsize=3, label="estimated (focal image), +- 1 sigma")  # fmt: skip
    true = [r.initial_true_strehl] + [i.true_strehl for i in r.iterations]
    has_truth = all(t is not None for t in true)
    if has_truth:
        a.plot(its, true, "s--", ms=4, label="true (simulator)")
    if r.fitting_limit_strehl is not None:
        a.axhline(r.fitting_limit_strehl, color="grey", ls=":", label="mirror fitting limit")
    a.plot([r.best_iteration], [r.best_measured()[0].value], "*", ms=14, color="gold", mec="k", zorder=5,
           label="best: its reference left on the loop")  # fmt: skip
    rejected = [(i.iteration, i.rejected_strehl) for i in r.iterations if i.rejected and i.rejected_strehl is not None]
    if rejected:
        x, y = zip(*rejected, strict=True)
        a.plot(x, y, "x", ms=9, mew=2, color="crimson", label="rejected update (undone)", zorder=5)
    ticks, labels = its, [str(i) for i in its]
    if r.final_strehl is not None:
        end = its[-1] + 1
        a.errorbar([end], [r.final_strehl], yerr=[r.final_strehl_uncertainty or 0.0], fmt="D", color="C0", mec="k",
                   capsize=3, label="final: that reference measured again")  # fmt: skip
        if r.final_true_strehl is not None and has_truth:
            a.plot([end], [r.final_true_strehl], "s", color="C1", mec="k")
        ticks, labels = [*its, end], [*labels, "final"]
    a.set_xlabel("iteration")
    a.set_ylabel("Strehl ratio")
    a.set_xticks(ticks, labels)
    a.grid(alpha=0.3)


def strehl_figure(record: RunRecord) -> Figure:
    """Strehl on the full scale, the same zoomed on the iterations, the estimated residual RMS (waves)."""
    r = record.result
    fig = Figure(figsize=(13, 4), layout="constrained")
    full, zoom, resid = fig.subplots(1, 3)
    _mark_iterations(full, record)
    full.set_ylim(0, 1.05)
    full.set_title("Strehl ratio per iteration")
    full.legend(loc="lower right", fontsize=8)
    _mark_iterations(zoom, record)
    late = [i.strehl for i in r.iterations] + [i.true_strehl for i in r.iterations if i.true_strehl is not None]
    late += [i.rejected_strehl for i in r.iterations if i.rejected_strehl is not None]
    late += [x for x in (r.final_strehl, r.final_true_strehl) if x is not None]
    if r.fitting_limit_strehl is not None:
        late.append(r.fitting_limit_strehl)
    if late:
        lo, hi = min(late), max(late)
        pad = max(0.1 * (hi - lo), 0.002)
        zoom.set_ylim(lo - pad, hi + pad)
        zoom.set_xlim(0.5, max(i.iteration for i in r.iterations) + (1.5 if r.final_strehl is not None else 0.5))
    zoom.set_title("the same, iterations only")
    if r.iterations:
        plot = resid.semilogy if any(i.residual_rms > 0 for i in r.iterations) else resid.plot  # all 0: exact
        plot([i.iteration for i in r.iterations], [i.residual_rms for i in r.iterations], "o-")
        resid.set_xticks([i.iteration for i in r.iterations])
    resid.set(xlabel="iteration", ylabel="estimated residual RMS (waves)", title="focus wavefront left (estimate)")
    resid.grid(alpha=0.3, which="both")
    return fig


def focal_figure(record: RunRecord) -> Figure:
    """The diffraction-limited image and every in-focus acquisition on one colour scale, with its Strehl."""
    panels = [("diffraction limit", record.diffraction_limited, 1.0)]
    panels += [(p.label, p.image, p.strehl) for p in record.panels]
    fig, axes = _grid(len(panels), 2.6)
    peak = float(record.diffraction_limited.max())
    h, w = record.diffraction_limited.shape
    s = record.pixel_scale
    extent = ((-CROP_PX - 0.5) * s, (CROP_PX - 0.5) * s, (-CROP_PX - 0.5) * s, (CROP_PX - 0.5) * s)
    im = None
    for a, (label, image, strehl) in zip(axes, panels, strict=True):
        crop = image[h // 2 - CROP_PX : h // 2 + CROP_PX, w // 2 - CROP_PX : w // 2 + CROP_PX]
        im = a.imshow(crop, origin="lower", extent=extent, vmin=0, vmax=peak, cmap="inferno")
        a.set_title(label + ("" if strehl is None else f"\nStrehl {strehl:.3f}"), fontsize=9)
        a.set_xlabel("x (λF/D)", fontsize=8)
        a.set_ylabel("y (λF/D)", fontsize=8)
        a.tick_params(labelsize=7)
    fig.colorbar(im, ax=axes, label="fraction of the frame's light per pixel", shrink=0.8)
    fig.suptitle(f"in-focus images (optical axis at 0, {s:g} λF/D per pixel), one colour scale", fontsize=10)
    return fig


def _map(a, coefficients: np.ndarray, limit: float, title: str):
    w = modes_to_map(coefficients, MAP_PX)
    im = a.imshow(w, origin="lower", extent=(-1, 1, -1, 1), cmap="RdBu_r", vmin=-limit, vmax=limit)
    rms, pv = float(wavefront_rms(coefficients)), float(np.nanmax(w) - np.nanmin(w))
    a.set_title(f"{title}\nRMS {rms:.4f}, PV {pv:.3f} waves", fontsize=9)
    a.set_xlabel("x (pupil radii)", fontsize=8)
    a.set_ylabel("y (pupil radii)", fontsize=8)
    a.tick_params(labelsize=7)
    return im


def _limit(maps: list[np.ndarray]) -> float:
    """A colour range centred on 0 that holds every map."""
    return max([float(np.nanmax(np.abs(modes_to_map(c, MAP_PX)))) for c in maps] + [1e-6])


def reference_figure(record: RunRecord) -> Figure:
    """The WFS reference the run left on the loop (Noll, waves; tip/tilt included: the pointing held)."""
    ref = np.asarray(record.result.reference)
    fig = Figure(figsize=(4.6, 4), layout="constrained")
    a = fig.subplots()
    im = _map(a, ref, _limit([ref]), "WFS reference after calibration")
    fig.colorbar(im, ax=a, label="waves")
    return fig


def maps_figure(coefficient_sets: list[np.ndarray], titles: list[str], title: str) -> Figure:
    """Wavefront maps of Noll coefficient sets (waves) on one colour scale centred on 0."""
    fig, axes = _grid(len(coefficient_sets), 2.6)
    limit = _limit(coefficient_sets)
    im = None
    for a, c, t in zip(axes, coefficient_sets, titles, strict=True):
        im = _map(a, np.asarray(c, float), limit, t)
    fig.colorbar(im, ax=axes, label="waves", shrink=0.8)
    fig.suptitle(title, fontsize=10)
    return fig


def estimates_figure(record: RunRecord) -> Figure | None:
    """Each iteration's estimate of the focus wavefront (what was left after its update), one centred scale."""
    its = record.result.iterations
    if not its:
        return None
    return maps_figure(
        [np.asarray(i.coefficients) for i in its],
        [f"iteration {i.iteration}" + (", rejected" if i.rejected else "") for i in its],
        "estimated focus wavefront after each iteration's update",
    )
