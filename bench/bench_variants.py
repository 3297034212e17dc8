"""The calibration on benches it was not tuned on: other plates, cameras mirrored, turned, rescaled or
cropped, a decentred WFS beam, biased and noisier cameras (sim/ variants), each on its own held-out
seed (seed_base + its index).  Seeds 100-110 chose no setting up to the modal interaction-matrix pass,
whose diagnosis looked at 100, 101 and 108; seeds 200-211 (`--seed-base 200`) chose nothing.

Per draw: the true Strehl per iteration against the mirror's fitting limit (within the safety limits,
the spot held), the registration found, the largest voltage, whether the loop was parked at the limits,
and the run's warnings.  Results append to out/bench/bench_variants.jsonl; a draw already there is
skipped (the run resumes).

    python bench/bench_variants.py [--iterations 5] [--only NAME ...] [--seed-base 200] [--out FILE]
    python bench/bench_variants.py --set calibration.modes=50 ...   # settings over each variant's, same seeds
    python bench/bench_variants.py --table      # the markdown table of BENCHMARKS.md from the results
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aoctl.config import Config  # noqa: E402
from aoctl.devices import open_devices  # noqa: E402
from aoctl.process import ProcessSettings, applied  # noqa: E402
from aoctl.session import build_loop, build_reconstructor, focal_model_shape, run_calibration  # noqa: E402
from sim.layouts import dense_plate_layout  # noqa: E402

OUT = ROOT / "out" / "bench" / "bench_variants.jsonl"

# name -> (config.toml sections as a dict, what it tests)
VARIANTS: dict[str, tuple[dict, str]] = {
    "default": ({}, "the project's own bench"),
    "free-plate": ({"sim": {"mirror": {"plate": "free"}}}, "a free-edge plate on a three-point mount"),
    "ring-gains": ({"sim": {"mirror": {"ring_gains": [1.0, 0.8, 1.2, 0.9]}}}, "segment rings 20 % apart in strength"),
    "focal-mirrored": ({"sim": {"focal": {"flip_x": True}}}, "the focal camera mirrored left-right"),
    "focal-turned-30": ({"sim": {"focal": {"rotation_deg": 30.0}}}, "the focal camera turned 30 deg"),
    "focal-scale-0.3": (
        {"sim": {"focal": {"pixel_scale": 0.3, "axis_offset_px": [3.3, -5.6], "bias_adu": 50.0}}},
        "0.3 lambda F/D per pixel (0.25 configured), the axis off-pixel, 50 ADU bias",
    ),
    "focal-roi": (
        {
            "sim": {"focal": {"size": 256}},
            "focal_camera": {"settings": {"roi": {"x": 40, "y": 56, "width": 160, "height": 160}}},
        },
        "a 256 x 256 sensor read through a 160 x 160 ROI",
    ),  # fmt: skip
    "wfs-decentred": (
        {"sim": {"wfs": {"beam_offset_px": [13.3, -20.7], "bias_adu": 30.0}}},
        "the WFS beam 24 px off the sensor centre, 30 ADU bias",
    ),
    "wfs-dim": ({"sim": {"wfs": {"photons": 5e6, "read_noise_e": 6.0}}}, "a WFS 4x darker with 6 e- read noise"),
    "wfs-dim-4-averages": (
        {"sim": {"wfs": {"photons": 5e6, "read_noise_e": 6.0}}, "loop": {"poke_averages": 4}},
        "the dim WFS with 4 frames per poke of the interaction matrix",
    ),
    "free-mirrored-turned": (
        {"sim": {"mirror": {"plate": "free"}, "focal": {"flip_x": True, "rotation_deg": 90.0}}},
        "free-edge plate, focal camera mirrored and turned 90 deg",
    ),
    "focal-mirrored-unregistered": (
        {"sim": {"focal": {"flip_x": True}}, "calibration": {"register_focal": False}},
        "the mirrored camera without registration: what the issue saw (not counted in the target)",
    ),
    "focal-stop-0.9": (
        {"sim": {"focal": {"mirror_scale": 0.9}}},
        "the focal path images the mirror at 0.9 of the WFS's scale: diversity and tilt probes 0.9 (not counted)",
    ),
    "weak-tilt-plate": (
        {"sim": {"mirror": {"plate": "free", "tilt_share": 0.15}}},
        "a free-edge plate that keeps 15 % of its own tip/tilt: little tilt stroke, coma with tilt",
    ),
    "weak-tilt-plate-unregistered": (
        {"sim": {"mirror": {"plate": "free", "tilt_share": 0.15}}, "calibration": {"register_focal": False}},
        "the weak-tilt plate without registration (an aligned focal camera), the pointing rule in force",
    ),
    "piezo-hysteresis-creep": (
        {"sim": {"mirror": {"piezo": {"hysteresis_v": 4.0, "creep_fraction": 0.1, "creep_tau_s": 5.0}}}},
        "piezo play of 4 V and 10 % of each step arriving late (5 s)",
    ),
    "layout-8-12-12-16": (
        {
            "mirror": {
                "layout": {
                    "rings": [
                        {"inner_mm": 0, "outer_mm": 25, "count": 8},
                        {"inner_mm": 25, "outer_mm": 40, "count": 12, "angle0_deg": 15},
                        {"inner_mm": 40, "outer_mm": 50, "count": 12},
                        {"inner_mm": 50, "outer_mm": 60, "count": 16, "angle0_deg": 12},
                    ],
                    "solid": 1,
                }
            }
        },
        "another 48-segment layout: 8, 12, 12 segments over the aperture and 16 on the rim",
    ),
    "weak-tilt-plate-mount": (
        {"sim": {"mirror": {"plate": "free", "tilt_share": 0.15}}, "tiptilt": {"driver": "sim"}},
        "the weak-tilt plate with a tip/tilt mount (axes turned 12 deg) holding the pointing and making the probes",
    ),
    "free-plate-mount-mirrored": (
        {"sim": {"mirror": {"plate": "free"}, "focal": {"flip_x": True}}, "tiptilt": {"driver": "sim"}},
        "a free-edge plate with a tip/tilt mount, the focal camera mirrored",
    ),
    "weak-tilt-plate-mirrored-turned": (
        {
            "sim": {
                "mirror": {"plate": "free", "tilt_share": 0.15},
                "focal": {"flip_x": True, "rotation_deg": 120.0, "pixel_scale": 0.3},
            }
        },
        "the weak-tilt plate without a mount, the focal camera mirrored, turned 120 deg, at 0.3 lambda F/D per px",
    ),
    "no-tilt-plate-turned": (
        {"sim": {"mirror": {"plate": "free", "tilt_share": 0.0}, "focal": {"rotation_deg": -90.0}}},
        "a free-edge plate with none of its own tip/tilt, no mount, the focal camera turned -90 deg",
    ),
    "dense-plate-100-modes": (
        {
            "mirror": {"layout": dense_plate_layout().model_dump()},
            "sim": {"aberrations": {"ncpa_modes": 100}},
            "loop": {"reference_modes": 120},
            "calibration": {"modes": 100},
        },
        "a 111-electrode plate (sim.layouts), NCPA over Noll 4-100, the calibration on 100 modes (issue 35, item 4)",
    ),
}


def merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def overrides(pairs: list[str]) -> dict:
    """`--set section.key=JSON` pairs as config sections, e.g. calibration.modes=50."""
    out: dict = {}
    for pair in pairs:
        dotted, sep, value = pair.partition("=")
        if not sep or not dotted:
            raise SystemExit(f"--set {pair!r}: expected section.key=value")
        *path, key = dotted.split(".")
        node = out
        for part in path:
            node = node.setdefault(part, {})
        node[key] = json.loads(value)
    return out


def run(name: str, index: int, iterations: int, seed_base: int = 100, extra: dict | None = None) -> dict:
    sections, what = VARIANTS[name]
    root = tempfile.mkdtemp(prefix=f"aoctl-variant-{name}-")
    base = {"sim": {"seed": seed_base + index}, "calibration": {"iterations": iterations, "run_root": root}}
    doc = merge(merge(base, sections), extra or {})
    config = Config.model_validate(doc)
    t0 = time.perf_counter()
    with open_devices(config) as devices:
        loop = build_loop(devices, config)
        loop.measure_interaction_matrix()
        loop.converge()
        reconstruct = build_reconstructor(config, focal_model_shape(devices, config))
        peak_v: list[float] = []

        def note_volts(item) -> None:
            peak_v.append(float(np.abs(devices.channels.total()).max()))

        start = loop.reference.copy()
        result, _ = run_calibration(devices, loop, config, reconstruct, progress=note_volts)
        limit = result.fitting_limit_strehl
        true = [r.true_strehl for r in result.iterations]
        reg = result.registration
        return {
            "variant": name,
            "what": what,
            "seed": seed_base + index,
            "overrides": extra or {},
            "initial_true_strehl": result.initial_true_strehl,
            "true_strehl": true,
            "estimated_strehl": [r.strehl for r in result.iterations],
            "rejected": [r.rejected for r in result.iterations],
            "fitting_limit_strehl": limit,
            "fitting_limit_held_strehl": result.fitting_limit_held_strehl,
            "fitting_limit_free_strehl": result.fitting_limit_free_strehl,
            "pointing_cost_strehl": [r.pointing_cost_strehl for r in result.iterations],
            "unseen_peak_v": [None if r.unseen is None else r.unseen.peak_v for r in result.iterations],
            "pointing_moved_lambda_d": [4.0 * float(np.linalg.norm(np.subtract(r.reference[1:3], start[1:3])))
                                        for r in result.iterations],
            "gap_at_4": None if len(true) < 4 else limit - true[3],
            "within_0.02_by_4": len(true) >= 4 and max(true[:4]) >= limit - 0.02 and true[3] >= limit - 0.02,
            "modes_kept": loop.control.modes_kept,
            "dropped_for_noise": loop.control.dropped_for_noise,
            "max_volts": max(peak_v) if peak_v else None,
            "parked": loop.parked(),
            "registration": None if reg is None else reg.summary(),
            "diversity_scale": None if result.diversity_check is None else result.diversity_check.scale,
            "diversity_wfs_scale": None if result.diversity_check is None else result.diversity_check.wfs_scale,
            "warnings": result.warnings,
            "seconds": time.perf_counter() - t0,
        }  # fmt: skip


def table(out: Path = OUT) -> str:
    """BENCHMARKS.md's table: per variant, the true Strehl at the start and at iterations 1-4 against the limit."""
    lines = [
        "| variant | seed | true Strehl: start -> it. 1, 2, 3, 4 | fitting limit | gap at 4 | modes kept (noise) "
        "| max V | registration |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for line in out.read_text().splitlines():
        r = json.loads(line)
        if r.get("error"):
            lines.append(f"| {r['variant']} | {r['seed']} | error: {r['error']} | | | | | |")
            continue
        t = ", ".join(f"{x:.3f}" for x in r["true_strehl"][:4])
        lines.append(
            f"| {r['variant']} | {r['seed']} | {r['initial_true_strehl']:.3f} -> {t} | {r['fitting_limit_strehl']:.3f} "
            f"| {r['gap_at_4']:.3f} | {r['modes_kept']} ({r['dropped_for_noise']}) | {r['max_volts']:.0f} "
            f"| {r['registration'] or 'off'} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--only", nargs="*", help="variants to run (default: all)")
    ap.add_argument("--table", action="store_true", help="print the results as BENCHMARKS.md's table")
    ap.add_argument("--out", type=Path, default=OUT, help="results file (a draw already in it is skipped)")
    ap.add_argument("--seed-base", type=int, default=100, help="variant i runs on seed seed_base + i (default 100)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON",
                    help="settings over each variant's, e.g. calibration.modes=50 (same seeds)")  # fmt: skip
    args = ap.parse_args()
    extra = overrides(args.set)
    if args.table:
        print(table(args.out))
        return
    done = set()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.out.exists():
        rows = [json.loads(line) for line in args.out.read_text().splitlines() if line.strip()]
        done = {(r["variant"], r["seed"]) for r in rows if r.get("overrides", {}) == extra}
    with applied(ProcessSettings()):
        for index, name in enumerate(VARIANTS):
            if (args.only and name not in args.only) or (name, args.seed_base + index) in done:
                continue
            try:
                row = run(name, index, args.iterations, args.seed_base, extra)
            except Exception as e:  # noqa: BLE001 - a variant that fails is a result too
                row = {"variant": name, "seed": args.seed_base + index, "overrides": extra,
                       "error": f"{type(e).__name__}: {e}"}  # fmt: skip
            print(json.dumps({k: row.get(k) for k in ("variant", "true_strehl", "fitting_limit_strehl", "error")}),
                  flush=True)  # fmt: skip
            with args.out.open("a") as f:
                f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
