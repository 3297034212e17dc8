"""Benchmark: the accuracy floor set by the model's pupil sampling (docs/conventions.md).

L-BFGS in float64 started at the true coefficients, on paper-protocol data made at 512
pixels across the pupil; the residual it ends at is the floor of that model sampling.

    python bench/sampling_floor.py [--modes 25 50 100] [--pupils 64 128 256] [--count 10]
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(__file__))
from lbfgs_protocol import test_set  # noqa: E402

from aoctl.core.optics.metrics import residual_rms  # noqa: E402
from calibration.dataset import load_npz  # noqa: E402
from calibration.lbfgs import LbfgsReconstructor  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", type=int, nargs="+", default=[25, 50, 100])
    p.add_argument("--pupils", type=int, nargs="+", default=[64, 128, 256])
    p.add_argument("--count", type=int, default=10)
    p.add_argument("--seed", type=int, default=2026)
    args = p.parse_args()
    print("| modes | model pupil px | median residual from the truth (waves) | max |")
    print("|---|---|---|---|")
    for modes in args.modes:
        data = load_npz(test_set(modes, 100, args.seed))
        amps, truth = data.amplitudes()[: args.count], data.coefficients[: args.count]
        for pupil in args.pupils:
            rec = LbfgsReconstructor(modes, pupil_pixels=pupil, dtype=torch.float64)
            res = [
                residual_rms(r.coefficients, t)
                for r, t in zip(rec.reconstruct_batch(amps, data.diversity, init=truth), truth, strict=True)
            ]
            print(f"| {modes} | {pupil} | {np.median(res):.1e} | {np.max(res):.1e} |", flush=True)


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):  # as aoctl's entry points do; threads set in main
        main()
