"""Benchmark: what each step of the paper's preprocessing costs (the NCC path on intensity frames).

On the cached sets of bench/camera_frames.py (25 modes, seed 2026), L-BFGS from zero with
the NCC objective, the frames turned into amplitudes with steps left out one at a time:
background (border median subtracted, negatives clipped), centring (whole-pixel move to
the centre of mass), both.  Printed as a table; nothing is cached.

    python bench/preprocess_ablation.py --variants clean b12_p1e6
"""

from __future__ import annotations

import argparse

import numpy as np

STEPS = {
    "all steps (the paper's)": (True, True),
    "no background step": (False, True),
    "no centring": (True, False),
    "neither": (False, False),
}


def amplitudes(images: np.ndarray, background: bool, centring: bool) -> np.ndarray:
    from calibration.preprocess import background_level, centre_on_mass

    out = np.empty(images.shape)
    for s, sample in enumerate(images):
        for k, frame in enumerate(sample.astype(float)):
            f = np.clip(frame - background_level(frame), 0.0, None) if background else frame
            f = centre_on_mass(f) if centring else f
            out[s, k] = np.sqrt(f / f.max())
    return out


def main() -> None:
    import torch
    from camera_frames import test_set

    from aoctl.core.optics.metrics import efficiency, residual_rms
    from calibration.dataset import load_npz
    from calibration.lbfgs import LbfgsReconstructor

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variants", nargs="+", default=["clean", "b12_p1e6"])
    p.add_argument("--count", type=int, default=100)
    args = p.parse_args()
    torch.set_num_threads(2)
    rec = LbfgsReconstructor(25)
    print("| data | preprocessing | median residual | mean residual | eff > 0.99 |")
    print("|---|---|---|---|---|")
    for variant in args.variants:
        data = load_npz(test_set(25, args.count, variant))
        for name, (background, centring) in STEPS.items():
            a = amplitudes(data.images, background, centring)
            c = np.array([r.coefficients for r in rec.reconstruct_batch(a, data.diversity)])
            res, eff = residual_rms(c, data.coefficients), efficiency(c, data.coefficients)
            print(f"| {variant} | {name} | {np.median(res):.2e} | {res.mean():.2e} | {np.mean(eff > 0.99):.2f} |")


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):  # as aoctl's entry points do; threads set in main
        main()
