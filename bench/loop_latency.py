"""Benchmark: Shack-Hartmann frame to mirror command, at the paper geometry, on the simulated bench.

The latency of one loop step runs from the frame being delivered to the command being
applied. It covers the centroids, the validity, the slopes against the reference, the
control matrix, the integrator, the projection into the safety limits, and the write
through the safety layer to the simulated controller. The frame rendering is excluded:
on the lab PC the camera does that. Each stage is also timed alone, on the same frames.
Then the same with a reference beyond the mirror's limits (1 wave of Noll 12 and 13), where
every step solves the constrained least-squares command ("saturated").

    python bench/loop_latency.py [--steps 300] [--runs 3] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from drivers.projection import project  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def run(steps: int) -> dict:
    from aoctl.config import Config
    from aoctl.devices import open_devices
    from aoctl.session import build_loop

    cfg = Config()
    with open_devices(cfg) as dev:
        loop = build_loop(dev, cfg)
        loop.measure_interaction_matrix()
        loop.converge()
        latencies = []
        for _ in range(steps):
            loop.step()
            latencies.append(loop.stats.latency_s)
        frames = [dev.wfs_camera.grab().pixels for _ in range(20)]
        stage = {}
        t = time.perf_counter()
        ms = [loop.wfs.measure(f) for f in frames * 5]
        stage["centroids_ms"] = (time.perf_counter() - t) / len(ms) * 1e3
        slopes, valid = ms[0].stacked()
        error = np.where(valid, slopes - loop.reference_slopes(), 0.0)
        t = time.perf_counter()
        for _ in range(100):
            loop.control.matrix @ error
        stage["control_matrix_ms"] = (time.perf_counter() - t) / 100 * 1e3
        mirror = dev.mirror
        v = dev.channels.total()
        t = time.perf_counter()
        for _ in range(100):
            project(mirror.limits, v, mirror.neighbours)
        stage["projection_ms"] = (time.perf_counter() - t) / 100 * 1e3
        t = time.perf_counter()
        for _ in range(100):
            dev.channels.set("loop", dev.channels.get("loop"))
        stage["apply_ms"] = (time.perf_counter() - t) / 100 * 1e3
        beyond = np.zeros(loop.modal.n_modes)
        beyond[[11, 12]] = 1.0
        loop.set_reference(beyond)
        loop.converge()
        saturations = loop.stats.saturations
        saturated = []
        for _ in range(steps):
            loop.step()
            saturated.append(loop.stats.latency_s)
        lat = np.array(latencies) * 1e3
        sat = np.array(saturated) * 1e3
        return {
            "subapertures": int(valid.sum() // 2),
            "steps": steps,
            "p50_ms": float(np.percentile(lat, 50)),
            "p99_ms": float(np.percentile(lat, 99)),
            **stage,
            "saturated_share": (loop.stats.saturations - saturations) / steps,
            "saturated_p50_ms": float(np.percentile(sat, 50)),
            "saturated_p99_ms": float(np.percentile(sat, 99)),
        }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the calibration's default is 1)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    for _ in range(args.runs):
        row = run(args.steps)
        row |= {"threads": args.threads, "machine": {"cpu": platform.machine(), "cores": os.cpu_count()}}
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):  # as aoctl's entry points do; threads set in main
        sys.exit(main())
