"""The calibration report: plots of a run directory's result (matplotlib, written as PNG)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .calibrate import CalibrationResult
from .wfs import modes_to_map


def write_report(
    run_dir: Path,
    result: CalibrationResult,
    dl_image: np.ndarray,
    images: list[np.ndarray],
    labels: list[str] | None = None,
) -> list[Path]:
    """Strehl and residual per iteration; focal images beside the diffraction-limited one (0-0.05); the reference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = []
    its = [0] + [r.iteration for r in result.iterations]
    strehl = [result.initial_strehl] + [r.strehl for r in result.iterations]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(its, strehl, "o-", label="estimated from the focal image")
    true = [result.initial_true_strehl] + [r.true_strehl for r in result.iterations]
    if all(t is not None for t in true):
        ax[0].plot(its, true, "s--", label="simulator truth")
    if result.fitting_limit_strehl is not None:
        ax[0].axhline(result.fitting_limit_strehl, color="grey", ls=":", label="mirror fitting limit")
    ax[0].set(xlabel="iteration", ylabel="Strehl ratio", ylim=(0, 1.02))
    ax[0].legend(loc="lower right")
    ax[1].semilogy([r.iteration for r in result.iterations], [r.residual_rms for r in result.iterations], "o-")
    ax[1].set(xlabel="iteration", ylabel="estimated residual RMS (waves)")
    fig.tight_layout()
    out.append(run_dir / "strehl_residual.png")
    fig.savefig(out[-1], dpi=110)
    plt.close(fig)

    n = len(images) + 1
    fig, axes = plt.subplots(1, n, figsize=(2.2 * n, 2.6))
    titles = ["diffraction limit"] + (labels or [f"acquisition {k + 1}" for k in range(len(images))])
    for a, img, title in zip(axes, [dl_image, *images], titles, strict=False):
        h, w = img.shape
        crop = (img / img.sum())[h // 2 - h // 8 : h // 2 + h // 8, w // 2 - w // 8 : w // 2 + w // 8]
        a.imshow(crop, vmin=0, vmax=0.05, cmap="inferno")  # unit flux: the DL peak is about 0.049
        a.set_title(title, fontsize=8)
        a.axis("off")
    fig.suptitle("focal images (central quarter), normalised to unit flux, on a 0 to 0.05 scale", fontsize=9)
    fig.tight_layout()
    out.append(run_dir / "focal_images.png")
    fig.savefig(out[-1], dpi=110)
    plt.close(fig)

    fig, a = plt.subplots(figsize=(4, 3.5))
    im = a.imshow(modes_to_map(np.asarray(result.reference)), cmap="RdBu_r")
    fig.colorbar(im, ax=a, label="waves")
    a.set_title("WFS reference after calibration")
    a.axis("off")
    fig.tight_layout()
    out.append(run_dir / "reference.png")
    fig.savefig(out[-1], dpi=110)
    plt.close(fig)
    return out
