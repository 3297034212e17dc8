"""The diversity check (aoctl/control/diversity_check.py) on frames made by HCIPy, an optics package this
project did not write, through a camera model: the measured diversity over the true one.

Per sample: protocol-like aberrations of 0.1-0.35 waves RMS (Noll 4-25), each plane its own pointing
(0.2 lambda/D RMS per axis), pixels that integrate over their area (3 x 3 sub-samples), the true diversity
0.9, 1.0 or 1.1 x the configured +-0.5 waves; a 12-bit camera (photon noise, 20 e- background, 3 e- read
noise, whole ADU, the focused peak at 3000 ADU), `--frames` frames averaged per plane, and the background
taken off as the calibration takes it (the border's median).  The estimate is the truth, or the truth
plus 0.05 waves RMS of error.  Rows: the check as shipped, and plain second moments of the whole frame
(the statistic it replaced) for comparison.

    pip install hcipy
    python bench/diversity_check_hcipy.py --seed 2051 --count 24 --frames 1 4
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from hcipy_render import intensities  # noqa: E402

from aoctl.control.diversity_check import measure_diversity  # noqa: E402
from aoctl.core.optics.imaging import PhaseDiversityModel  # noqa: E402
from calibration.preprocess import background_level  # noqa: E402
from calibration.protocol import sample_coefficients  # noqa: E402

DIVERSITY = np.array([-0.5, 0.0, 0.5])
MODES = 25


def plain_moments_scale(images: np.ndarray, estimate: np.ndarray, model: PhaseDiversityModel) -> float:
    """The statistic the check used before: second moments over the whole frame about each centroid, the
    ratio of the planes' second differences to the model's at the configured diversity."""

    def moments(img: np.ndarray) -> np.ndarray:
        h, w = img.shape[-2:]
        yy, xx = np.mgrid[0:h, 0:w]
        flux = img.sum(axis=(-2, -1))
        cy = (img * yy).sum(axis=(-2, -1)) / flux
        cx = (img * xx).sum(axis=(-2, -1)) / flux
        r2 = (yy[None] - cy[:, None, None]) ** 2 + (xx[None] - cx[:, None, None]) ** 2
        return (img * r2).sum(axis=(-2, -1)) / flux

    c = np.zeros((1, MODES))
    c[0] = estimate
    with torch.no_grad():
        rendered = model.intensity(c, DIVERSITY)[0].double().numpy()
    curvature = lambda m: m[0] + m[2] - 2 * m[1]  # noqa: E731
    ratio = curvature(moments(images)) / curvature(moments(rendered))
    return float(np.sqrt(ratio)) if ratio > 0 else float("nan")


def camera(electrons: np.ndarray, frames: int, rng: np.random.Generator) -> np.ndarray:
    """`frames` 12-bit frames averaged, per plane, less the border's median."""
    raw = np.mean(
        [np.clip(np.floor(rng.poisson(electrons + 20.0) + rng.normal(0, 3.0, electrons.shape) + 0.5), 0, 4095)
         for _ in range(frames)], axis=0,
    )  # fmt: skip
    return np.stack([p - background_level(p, 4) for p in raw])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=2051)
    ap.add_argument("--count", type=int, default=24)
    ap.add_argument("--frames", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench" / "diversity_check_hcipy.jsonl")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    model = PhaseDiversityModel(MODES, 128, (128, 128), 0.25)
    rows: dict[str, list[float]] = {}
    for k in range(args.count):
        c = sample_coefficients(MODES, 1, rng, scale=1.0)[0]
        c[:3] = 0.0
        c *= rng.uniform(0.1, 0.35) / np.sqrt(np.sum(c**2))
        err = sample_coefficients(MODES, 1, rng, scale=1.0)[0]
        err[:3] = 0.0
        err *= 0.05 / np.sqrt(np.sum(err**2))
        true = (0.9, 1.0, 1.1)[k % 3]
        pointing = rng.normal(0.0, 0.2 / 4.0, (3, 2))  # 0.2 lambda/D RMS per axis, in waves of Noll 2/3
        planes = np.array([
            intensities(np.concatenate([[0.0], c[1:3] + pointing[p], c[3:]]), (true * DIVERSITY[p],), integrate=3)[0, 0]
            for p in range(3)
        ])  # fmt: skip
        electrons = planes / planes[1].max() * 3000.0
        for n in args.frames:
            frames = camera(electrons, n, rng)
            for name, estimate in (("truth", c), ("0.05 waves off", c + err)):
                rows.setdefault(f"shipped, {n} frames, estimate {name}", []).append(
                    measure_diversity(frames, DIVERSITY, estimate, model).scale / true
                )
                rows.setdefault(f"plain moments, {n} frames, estimate {name}", []).append(
                    plain_moments_scale(frames, estimate, model) / true
                )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("a") as f:
        for name, v in rows.items():
            a = np.asarray(v)
            row = {"seed": args.seed, "row": name, "n": len(a), "mean": float(a.mean()), "min": float(a.min()),
                   "max": float(a.max()), "over_5pct": int(np.sum(np.abs(a - 1) > 0.05))}  # fmt: skip
            f.write(json.dumps(row) + "\n")
            spread = f"{a.min():.3f}-{a.max():.3f}"
            print(f"| {name} | {len(a)} | {a.mean():.3f} | {spread} | {row['over_5pct']} |", flush=True)


if __name__ == "__main__":
    main()
