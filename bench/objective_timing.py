"""Benchmark: one objective + gradient evaluation on three 128 x 128 planes (Rodimkov et al. sec. 3.4).

Times the NCC objective and its gradient for the MFT and FFT propagation paths at the
model's pupil sampling, float32 and float64, median of many calls after a warm-up.

    python bench/objective_timing.py [--modes 25] [--threads 2] [--repeats 300]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import torch

from aoctl.core.optics.allocator import keep_freed_memory
from calibration.lbfgs import LbfgsReconstructor, default_pupil_pixels
from calibration.protocol import sample_coefficients
from calibration.synthetic import SyntheticSpec, render

DIV = (-0.5, 0.0, 0.5)


def time_objective(
    modes: int, pupil: int, method: str, dtype: torch.dtype, data: np.ndarray, repeats: int, direct: bool
) -> float:
    """Median seconds of one value + gradient: `direct` is what L-BFGS calls, else torch autograd."""
    rec = LbfgsReconstructor(modes, pupil_pixels=pupil, method=method, dtype=dtype)
    objective = rec.objective(data, DIV)
    a = torch.zeros(1, modes, dtype=dtype)
    a[0, 3:] = 0.01
    a.requires_grad_(not direct)

    def once() -> None:
        if direct:
            objective.value_and_grad(a)
            return
        a.grad = None
        objective(a).sum().backward()

    for _ in range(20):
        once()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        once()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", type=int, nargs="+", default=[25, 50, 100])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=300)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    keep_freed_memory()
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads"
    )
    print("| modes | pupil px | path | dtype | objective+gradient, ms: direct (L-BFGS) | via autograd |")
    print("|---|---|---|---|---|---|")
    for modes in args.modes:
        truth = sample_coefficients(modes, 1, np.random.default_rng(0))
        data = render(SyntheticSpec(n_modes=modes, count=1, pupil_pixels=512), truth)[0]
        pupils = sorted({default_pupil_pixels(modes), 64, 256} if modes == 25 else {default_pupil_pixels(modes)})
        for pupil in pupils:
            for method in ("mft", "fft"):
                for dtype in (torch.float32, torch.float64):
                    ms = [
                        1e3 * time_objective(modes, pupil, method, dtype, data, args.repeats, direct)
                        for direct in (True, False)
                    ]
                    name = str(dtype).removeprefix("torch.")
                    print(f"| {modes} | {pupil} | {method} | {name} | {ms[0]:.2f} | {ms[1]:.2f} |", flush=True)


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):  # as aoctl's entry points do; threads set in main
        main()
