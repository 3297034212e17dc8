"""Benchmark: wall time of zero-init L-BFGS reconstructions on the paper protocol, one process.

One sample at a time (the latency a user sees) and the whole set as one batch (the
throughput), torch on `--threads` threads, on the fixed-seed test set of
bench/lbfgs_protocol.py.

    python bench/reconstruction_timing.py [--modes 25] [--count 50] [--threads 2]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(__file__))
from lbfgs_protocol import test_set  # noqa: E402

from aoctl.core.optics.metrics import efficiency  # noqa: E402
from calibration.dataset import load_npz  # noqa: E402
from calibration.lbfgs import LbfgsReconstructor  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", type=int, nargs="+", default=[25])
    p.add_argument("--count", type=int, default=50)
    p.add_argument("--seed", type=int, default=2026)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads"
    )
    print("| modes | samples | one at a time: median s (mean) | as one batch: s/sample | eff > 0.99 |")
    print("|---|---|---|---|---|")
    for modes in args.modes:
        data = load_npz(test_set(modes, 100, args.seed))
        amps = data.amplitudes()[: args.count]
        rec = LbfgsReconstructor(modes)
        rec.reconstruct(amps[0], data.diversity)  # warm-up (first use of the optimiser and kernels)
        single = [rec.reconstruct(a, data.diversity) for a in amps]
        t0 = time.perf_counter()
        batch = rec.reconstruct_batch(amps, data.diversity)
        per_sample = (time.perf_counter() - t0) / len(amps)
        sec = np.array([r.seconds for r in single])
        eff = np.array([efficiency(r.coefficients, t) for r, t in zip(single, data.coefficients, strict=False)])
        print(
            f"| {modes} | {len(amps)} | {np.median(sec):.3f} ({sec.mean():.3f}) | {per_sample:.3f} "
            f"| {np.mean(eff > 0.99):.2f} |",
            flush=True,
        )
        del batch


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):  # as aoctl's entry points do; threads set in main
        main()
