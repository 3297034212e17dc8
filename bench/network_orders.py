"""Benchmark: which radial orders a network's first guess gets, on Table 1's cached test sets.

For each set the guess's residual (waves RMS, Noll j >= 4) by input RMS, and for weak (under
0.4 waves) and strong inputs each radial order's mean least-squares slope of guess on truth
(1: the order is guessed in full, 0: not at all).  The guess is `--method nn`'s: the network
on the sets' normalised amplitudes.

    python bench/network_orders.py --modes 100 --seeds 2040 2042 2026
    python bench/network_orders.py --modes 100 --model runs/unet100_cont/model.pt

The sets are bench/data/table1_clean_m<modes>_n<count>_s<seed>.npz, which bench/table1.py
writes on its first run.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parent / "data"
WEAK_WAVES = 0.4
BINS = ((0.0, 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 0.8), (0.8, np.inf))


def order_slopes(guess: np.ndarray, truth: np.ndarray, orders: np.ndarray) -> dict[int, float]:
    """Radial order -> mean over its modes of sum(guess * truth) / sum(truth^2) over the samples."""
    slope = (guess * truth).sum(axis=0) / np.maximum((truth**2).sum(axis=0), 1e-12)
    return {int(n): float(slope[orders == n].mean()) for n in np.unique(orders) if n >= 2}


def main() -> None:
    import torch

    from aoctl.core.optics.metrics import residual_rms, wavefront_rms
    from calibration.dataset import load_npz
    from calibration.hybrid import NetworkReconstructor
    from calibration.network import TrainedNetwork, resolve_model_path
    from calibration.protocol import radial_orders

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", type=int, default=100)
    p.add_argument("--seeds", type=int, nargs="+", default=[2040, 2042, 2026])
    p.add_argument("--model", default=None, help="a model.pt; default: the shipped one for --modes")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    model = resolve_model_path(args.model, args.modes)
    network = TrainedNetwork(model)
    guesses, truths = [], []
    for seed in args.seeds:
        paths = sorted(DATA.glob(f"table1_clean_m{args.modes}_n*_s{seed}.npz"))
        if not paths:
            raise SystemExit(f"no cached set for {args.modes} modes, seed {seed}: run bench/table1.py first")
        data = load_npz(paths[0])
        net = NetworkReconstructor(network, args.modes, data.pixel_scale)  # refuses a set it was not trained for
        guess = np.array([r.coefficients for r in net.reconstruct_batch(data.amplitudes(), data.diversity)])
        r = residual_rms(guess, data.coefficients)
        print(f"{model.name} seed {seed}: guess residual mean {r.mean():.3f}, median {np.median(r):.3f} waves")
        guesses.append(guess)
        truths.append(data.coefficients)
    guess, truth = np.concatenate(guesses), np.concatenate(truths)
    r, t = residual_rms(guess, truth), wavefront_rms(truth)
    print("input RMS (waves) | n | guess residual | residual / input")
    for lo, hi in BINS:
        m = (t >= lo) & (t < hi)
        if m.any():
            print(f"{lo:.1f}-{hi:.1f} | {m.sum()} | {r[m].mean():.3f} | {(r[m] / t[m]).mean():.2f}")
    orders = radial_orders(args.modes)
    for label, m in ((f"under {WEAK_WAVES}", t < WEAK_WAVES), (f"over {WEAK_WAVES}", t >= WEAK_WAVES)):
        slopes = order_slopes(guess[m], truth[m], orders)
        listed = ", ".join(f"{n}: {s:.2f}" for n, s in slopes.items())
        print(f"inputs {label} waves ({m.sum()}), slope by radial order: {listed}")


if __name__ == "__main__":
    main()
