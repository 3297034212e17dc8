"""Benchmark: simulated frames per second through the camera interfaces (paper geometry).

A Shack-Hartmann frame (1124 lenslets, 1024 x 1024 px, photon and read noise, 12 bit) and
a focal frame (128 x 128 at 0.25 lambda F/D from a 128-px pupil, Poisson noise), each a
full `grab()` with the mirror holding a random vector.  Targets: >= 50 and >= 200 frames/s.

    python bench/sim_rendering.py [--threads 2] [--frames 200]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch


def rate(grab, frames: int) -> tuple[float, float]:
    for _ in range(5):
        grab()
    times = []
    for _ in range(frames):
        t = time.perf_counter()
        grab()
        times.append(time.perf_counter() - t)
    return 1.0 / statistics.median(times), len(times) / sum(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--frames", type=int, default=200)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    from sim.bench import SimulatedBench
    from sim.devices import SimFocalCamera, SimMirror, SimShackHartmannCamera

    bench = SimulatedBench()
    with SimMirror(bench) as dm, SimShackHartmannCamera(bench) as wfs, SimFocalCamera(bench) as focal:
        dm.write(np.random.default_rng(0).uniform(-20, 20, dm.n_electrodes))
        print(f"{os.cpu_count()} cores, torch {torch.__version__}, {args.threads} threads")
        print(f"{bench.wfs.n_lenslets} lenslets on {wfs.sensor_shape[0]} x {wfs.sensor_shape[1]} px")
        med, mean = rate(wfs.grab, args.frames)
        print(f"Shack-Hartmann frame: {med:.0f} frames/s median ({mean:.0f} mean)")
        med, mean = rate(focal.grab, args.frames)
        print(f"focal frame: {med:.0f} frames/s median ({mean:.0f} mean)")


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):  # as aoctl's entry points do; threads set in main
        main()
