"""Benchmark: NCPA calibration on the simulated bench over seeds (true and estimated Strehl per iteration).

Seed k draws the bench (common path, NCPA shape, noise) from seed k and sets the NCPA RMS
to 0.15 + 0.05 k waves over Noll 4..25 (0.15 to 0.6 for k = 0..9); camera noise as in
config.toml.  Each run: interaction matrix, loop closed, `iterations` calibration
iterations; per iteration the estimated and the true Strehl are recorded with the
mirror's fitting limit.  Results are appended per seed to a JSON-lines file.

    python bench/calibration_protocol.py --seeds 0 1 2 3 4 5 6 7 8 9 --iterations 9
    python bench/calibration_protocol.py --summary
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[1] / "out" / "bench" / "calibration_protocol.jsonl"


def run_seed(seed: int, iterations: int, later_gain: float | None = None, objective: str | None = None) -> dict:
    import torch

    from aoctl.config import Config
    from aoctl.control.calibrate import Calibration
    from aoctl.devices import open_devices
    from aoctl.session import build_loop, build_reconstructor
    from sim.settings import AberrationSettings

    torch.set_num_threads(1)
    base = Config()
    ncpa = 0.15 + 0.05 * seed
    cfg = base.model_copy(
        update={
            "sim": base.sim.model_copy(
                update={"seed": seed, "aberrations": AberrationSettings(ncpa_rms_waves=ncpa, ncpa_modes=25)}
            ),
            "calibration": base.calibration.model_copy(update={"iterations": iterations, "later_gain": later_gain}),
            "reconstruction": base.reconstruction.model_copy(
                update={} if objective is None else {"objective": objective}
            ),
        }
    )
    t0 = time.perf_counter()
    with open_devices(cfg) as dev, tempfile.TemporaryDirectory() as tmp:
        loop = build_loop(dev, cfg)
        loop.measure_interaction_matrix()
        loop.converge()
        t_setup = time.perf_counter() - t0
        cal = Calibration(loop, dev.focal_camera, build_reconstructor(cfg, dev.focal_camera.sensor_shape),
                          cfg.calibration, Path(tmp) / "run", truth=dev.truth)  # fmt: skip
        result = cal.run()
    return {
        "seed": seed,
        "ncpa_rms": ncpa,
        "later_gain": later_gain,
        "objective": cfg.reconstruction.objective,
        "setup_s": t_setup,
        "initial_true_strehl": result.initial_true_strehl,
        "fitting_limit": result.fitting_limit_strehl,
        "fitting_limit_unlimited": result.fitting_limit_unlimited_strehl,
        "true": [r.true_strehl for r in result.iterations],
        "estimated": [r.strehl for r in result.iterations],
        "uncertainty": [r.strehl_uncertainty for r in result.iterations],
        "seconds": [r.seconds for r in result.iterations],
        "diversity_scale": None if result.diversity_check is None else result.diversity_check.scale,
        "diversity_wfs_scale": None if result.diversity_check is None else result.diversity_check.wfs_scale,
        "warnings": result.warnings,
        "unseen_rms_v": [None if r.unseen is None else r.unseen.rms_v for r in result.iterations],
        "unseen_peak_v": [None if r.unseen is None else r.unseen.peak_v for r in result.iterations],
        "unseen_room_strehl": [r.unseen_room_strehl for r in result.iterations],
        "command_peak_v": [None if r.unseen is None else r.unseen.command_peak_v for r in result.iterations],
    }


def _within(row: dict) -> str:
    """How many iterations' estimates lie within 1 and 2 of their uncertainties of the truth ('-': not recorded)."""
    u = row.get("uncertainty")
    if not u or any(x is None for x in u):
        return "-"
    z = np.abs(np.array(row["estimated"]) - np.array(row["true"])) / np.array(u)
    return f"{int(np.sum(z < 1))} / {int(np.sum(z < 2))} of {len(z)}"


def summary(path: Path) -> None:
    rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    print("| seed | NCPA RMS | fitting limit | true Strehl per iteration 1..N | max \\|est - true\\| "
          "| within 1 / 2 sigma | s/iteration |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    ok2 = ok4 = mono = 0
    for r in sorted(rows, key=lambda r: r["seed"]):
        t, e = np.array(r["true"]), np.array(r["estimated"])
        fit = r["fitting_limit"]
        ok2 += bool(t[:2].max() >= 0.96)
        ok4 += bool(t[:4].max() >= min(0.98, fit - 0.01))
        mono += bool(np.all(t[3:] >= t[3] - 0.01)) if len(t) > 3 else 0
        print(
            f"| {r['seed']} | {r['ncpa_rms']:.2f} | {fit:.3f} | {' '.join(f'{x:.3f}' for x in t)} "
            f"| {np.abs(e - t).max():.3f} | {_within(r)} | {np.mean(r['seconds']):.1f} |"
        )
    n = len(rows)
    print(
        f"\nStrehl >= 0.96 within 2 iterations: {ok2}/{n}; by iteration 4 >= 0.98 or fitting limit - 0.01: "
        f"{ok4}/{n}; no decline (> 0.01) after iteration 4: {mono}/{n}"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    p.add_argument("--iterations", type=int, default=9)
    p.add_argument("--later-gain", type=float, help="calibration gain from iteration 2 on (default: config)")
    p.add_argument("--objective", choices=["auto", "frames", "ncc"], help="reconstruction objective (default: config)")
    p.add_argument("--out", default=str(OUT))
    p.add_argument("--summary", action="store_true")
    args = p.parse_args()
    out = Path(args.out)
    if args.summary:
        summary(out)
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    for seed in args.seeds:
        t = time.perf_counter()
        row = run_seed(seed, args.iterations, args.later_gain, args.objective)
        with out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        strehls = " ".join(f"{x:.3f}" for x in row["true"])
        print(f"seed {seed}: true Strehl {strehls} ({time.perf_counter() - t:.0f} s)", file=sys.stderr)


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):  # as aoctl's entry points do; threads set in main
        main()
