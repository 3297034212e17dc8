"""Benchmark: the calibration's Strehl estimate and its uncertainty against the simulated bench's truth.

For each seed the bench is calibrated (4 iterations) to find a corrected reference; then, at the
start reference (zeros: the NCPA uncorrected) and at the corrected one, the focal camera is
registered afresh `--registrations` times and each registration measures the in-focus plane
`--repeats` times (frames_per_plane frames and the long exposure, as a calibration does).  Each
measurement gives the estimate, its uncertainty (aoctl/control/strehl.py) and the truth then.  The
summary per state: the estimate's error against the truth (mean, RMS), the mean uncertainty, the
spread of z = error / uncertainty and how often |z| < 1 and < 2.  `--camera turned` turns the
simulated focal camera by 20 degrees, so the frames are resampled into the models' frame.

    python bench/strehl_uncertainty.py --seeds 11 12 --camera aligned
    python bench/strehl_uncertainty.py --seeds 11 12 --camera turned
    python bench/strehl_uncertainty.py --summary
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[1] / "out" / "bench" / "strehl_uncertainty.jsonl"
TURNED_DEG = 20.0


def run_seed(seed: int, camera: str, registrations: int, repeats: int) -> list[dict]:
    import torch

    from aoctl.config import load_config
    from aoctl.control.acquisition import DiversityAcquisition
    from aoctl.control.run_record import RunRecorder
    from aoctl.devices import open_devices
    from aoctl.session import build_loop, build_reconstructor, focal_model_shape, run_calibration

    torch.set_num_threads(1)
    base = load_config(Path(__file__).resolve().parents[1] / "config.toml")
    tmp = Path(tempfile.mkdtemp())
    focal = base.sim.focal.model_copy(update={"rotation_deg": TURNED_DEG if camera == "turned" else 0.0})
    cfg = base.model_copy(
        update={
            "sim": base.sim.model_copy(update={"seed": seed, "focal": focal}),
            "calibration": base.calibration.model_copy(update={"iterations": 4, "run_root": str(tmp / "runs")}),
        }
    )
    rows = []
    with open_devices(cfg) as dev:
        loop = build_loop(dev, cfg)
        loop.measure_interaction_matrix()
        loop.converge()
        result, _ = run_calibration(dev, loop, cfg, build_reconstructor(cfg, focal_model_shape(dev, cfg)))
        states = {"start": np.zeros(len(result.reference)), "corrected": np.asarray(result.reference)}
        one_plane = cfg.calibration.model_copy(update={"diversity": [0.0]})
        for state, reference in states.items():
            for g in range(registrations):
                recorder = RunRecorder(tmp / f"{state}{g}", tmp / "runs")
                planes = DiversityAcquisition(loop, dev.focal_camera, one_plane, recorder, truth=dev.truth)
                for r in range(repeats):
                    acq = planes.acquire(reference)
                    strehl = planes.strehl(acq)
                    reg = planes.registration
                    rows.append({
                        "seed": seed, "camera": camera, "state": state, "registration": g, "repeat": r,
                        "estimate": strehl.value, "uncertainty": strehl.uncertainty, "true": acq.true_strehl,
                        "scale": reg.pixel_scale, "scale_uncertainty": reg.scale_uncertainty,
                        "resampled": not planes.canonical.exact,
                    })  # fmt: skip
                    print(json.dumps(rows[-1]), flush=True)
    return rows


def summary(rows: list[dict]) -> None:
    print("| camera | state | measurements | mean true | mean error | RMS error | mean uncertainty | std z "
          "| within 1 sigma | within 2 sigma |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    keys = sorted({(r["camera"], r["state"]) for r in rows}, key=lambda k: (k[0], k[1] != "start"))
    for camera, state in keys:
        sel = [r for r in rows if r["camera"] == camera and r["state"] == state and r["uncertainty"]]
        err = np.array([r["estimate"] - r["true"] for r in sel])
        u = np.array([r["uncertainty"] for r in sel])
        z = err / u
        print(f"| {camera} | {state} | {len(sel)} | {np.mean([r['true'] for r in sel]):.4f} | {err.mean():+.4f} | "
              f"{np.sqrt(np.mean(err**2)):.4f} | {u.mean():.4f} | {z.std():.2f} | {np.mean(np.abs(z) < 1):.0%} | "
              f"{np.mean(np.abs(z) < 2):.0%} |")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="*", default=[11, 12])
    parser.add_argument("--camera", choices=["aligned", "turned"], default="aligned")
    parser.add_argument("--registrations", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--summary", action="store_true", help="summarise the recorded runs only")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    if not args.summary:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        done = set()
        if args.out.exists():
            done = {(r["seed"], r["camera"]) for r in map(json.loads, args.out.read_text().splitlines())}
        for seed in args.seeds:
            if (seed, args.camera) in done:
                continue
            rows = run_seed(seed, args.camera, args.registrations, args.repeats)
            with args.out.open("a") as f:
                f.writelines(json.dumps(r) + "\n" for r in rows)
    summary([json.loads(line) for line in args.out.read_text().splitlines()])


if __name__ == "__main__":
    main()
