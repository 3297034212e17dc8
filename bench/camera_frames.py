"""Benchmark: Table 1 on camera-like frames, the frame objective against the paper's NCC path.

Test sets follow the paper protocol (seed 2026, never used to choose a setting), made at
512 pixels across the pupil, in 128 x 128 frames at 0.25 lambda F/D, and seen by:
- `amplitude`: |E| normalised (the paper's input; reference rows);
- `clean`: |E|^2, what a noiseless camera records;
- `bB_pP`: a B-bit camera, P photo-electrons per plane, read noise 3 e-, a background of
  20 e- per pixel, auto exposure (peak at 80 % of full scale), rounding; the spot moved by
  up to +-7 pixels in x and y (the paper's augmentation range), sub-pixel, by tip/tilt;
- `hcipy_clean`, `hcipy_b12_p1e6`: the same made by HCIPy (bench/hcipy_render.py), an
  optics package we did not write; its camera pixels integrate over their area.
Rows: L-BFGS from zero and the hybrid (at the mode counts with a shipped network), with the frame objective (`frames`,
the default for intensities) and the paper's NCC of preprocessed amplitudes (`ncc`).
`--crb` measures the error at 0.1 waves RMS against the Cramer-Rao bound, 1e4-1e7 photons, with
each plane's pointing fitted (the default; its bound has them as nuisance parameters too).
Every sample is appended to a JSON-lines file as it finishes (resumable); `--summary`
prints the tables.

    python bench/camera_frames.py --modes 25 --variants clean b12_p1e6 --methods zero hybrid
    python bench/camera_frames.py --crb
    python bench/camera_frames.py --summary
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from lbfgs_protocol import _ci

HERE = Path(__file__).resolve().parent
DATA = HERE / "data"
RESULTS = HERE.parent / "out" / "bench"
DEFAULT_OUT = RESULTS / "camera_frames.jsonl"
SEED = 2026
MAX_SHIFT_PX = 7.0
VARIANTS = (
    "amplitude",
    "clean",
    "b8_p1e6",
    "b12_p1e4",
    "b12_p1e6",
    "b16_p1e7",
    "hcipy_clean",
    "hcipy_b12_p1e6",
)
INTEGRATE = 3  # hcipy camera variants: each pixel integrates 3 x 3 sub-samples


def camera_of(variant: str):
    from aoctl.core.optics.camera import CameraModel

    bits, photons = variant.removeprefix("hcipy_").split("_")
    return CameraModel(photons=float(photons[1:]), background=20.0, read_noise=3.0, bit_depth=int(bits[1:]))


def test_set(modes: int, count: int, variant: str) -> Path:
    """The cached set (images, truth with its tip/tilt) of one variant."""
    import torch

    from calibration.dataset import PhaseDiversitySet, save_npz
    from calibration.frame_objective import tilt_per_pixel
    from calibration.protocol import sample_coefficients
    from calibration.synthetic import Renderer, SyntheticSpec

    path = DATA / f"camera_{variant}_m{modes}_n{count}_s{SEED}.npz"
    if path.exists():
        return path
    rng = np.random.default_rng([SEED, modes])
    truth = sample_coefficients(modes, count, rng)
    clean = variant in ("amplitude", "clean", "hcipy_clean")
    if not clean:
        truth[:, 1:3] = rng.uniform(-MAX_SHIFT_PX, MAX_SHIFT_PX, (count, 2)) * tilt_per_pixel(0.25)
    spec = SyntheticSpec(n_modes=modes, count=count, pupil_pixels=512)
    torch.set_num_threads(2)
    if variant.startswith("hcipy_"):
        from hcipy_render import intensities

        integrate = 1 if clean else INTEGRATE
        amplitudes = np.sqrt(intensities(truth, spec.diversity, integrate=integrate))
    else:
        amplitudes = Renderer(spec)(truth)
    if variant == "amplitude":
        images, kind = amplitudes, "amplitude"
    elif clean:
        images, kind = amplitudes.astype(np.float64) ** 2, "intensity"
    else:
        camera = camera_of(variant)
        images = np.stack(
            [
                camera.expose(amplitudes[s].astype(np.float64) ** 2, np.random.default_rng([SEED, s]))
                for s in range(count)
            ]
        ).astype(np.uint16)
        kind = "intensity"
    data = PhaseDiversitySet(
        images=images,
        diversity=spec.diversity,
        pixel_scale=0.25,
        kind=kind,
        coefficients=truth,
        saturation=None if clean else float(2 ** camera_of(variant).bit_depth - 1),
    )
    save_npz(path, data)
    return path


def _reconstructor(method: str, modes: int, objective: str, data):
    from calibration.reconstruct import make_reconstructor
    from calibration.settings import ReconstructionOptions

    settings = ReconstructionOptions(
        modes=modes, method="lbfgs" if method == "zero" else "hybrid", objective=objective, seed=10_000
    )
    return make_reconstructor(settings, data.shape, data.pixel_scale, data.diversity)


def _done(out: Path) -> set[tuple]:
    if not out.exists():
        return set()
    rows = (json.loads(ln) for ln in out.read_text().splitlines() if ln.strip())
    return {(r["variant"], r["modes"], r["method"], r["objective"], r["sample"]) for r in rows if "variant" in r}


def run(args: argparse.Namespace) -> None:
    import torch

    from aoctl.core.optics.metrics import efficiency, residual_rms, wavefront_rms
    from calibration.dataset import load_npz
    from calibration.network import shipped_model
    from calibration.quality import warnings
    from calibration.reconstruct import prepared_input

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = _done(out)
    for modes in args.modes:
        count = args.count or (100 if modes == 25 else 50)
        for variant in args.variants:
            data = load_npz(test_set(modes, count, variant))
            for objective in args.objectives:
                inputs = None
                for method in args.methods:
                    if method == "hybrid" and shipped_model(modes) is None:
                        continue
                    todo = [i for i in range(count) if (variant, modes, method, objective, i) not in done]
                    if not todo:
                        continue
                    if inputs is None:
                        try:
                            inputs, notes = prepared_input(data, objective)
                        except Exception as e:  # noqa: BLE001 - a refused set is a result too
                            print(f"{variant} {objective}: refused ({e})", file=sys.stderr)
                            break
                    rec = _reconstructor(method, modes, objective, data)
                    print(f"{variant} {modes} modes, {method}/{objective}: {len(todo)} samples", file=sys.stderr)
                    t0 = time.time()
                    with out.open("a") as f:
                        for lo in range(0, len(todo), args.batch):
                            idx = todo[lo : lo + args.batch]
                            for i, r in zip(idx, rec(inputs[idx], idx[0]), strict=True):
                                truth = data.coefficients[i]
                                row = {
                                    "variant": variant,
                                    "modes": modes,
                                    "method": method,
                                    "objective": objective,
                                    "sample": i,
                                    "residual_rms": float(residual_rms(r.coefficients, truth)),
                                    "efficiency": float(efficiency(r.coefficients, truth)),
                                    "rms_true": float(wavefront_rms(truth)),
                                    "seconds": r.seconds,
                                    "evaluations": r.evaluations,
                                    "warnings": [*notes[i], *warnings(r, data.diversity)],
                                }
                                f.write(json.dumps(row) + "\n")
                            f.flush()
                    print(f"  {time.time() - t0:.0f} s", file=sys.stderr)


def run_crb(args: argparse.Namespace) -> None:
    """RMS error at 0.1 waves (25 modes, zero start, noise measured in the frames) against the bound."""
    import torch

    from aoctl.core.optics.camera import CameraModel
    from aoctl.core.optics.imaging import PhaseDiversityModel
    from calibration.crb import crb_rms
    from calibration.frames import prepare_frames
    from calibration.lbfgs import LbfgsReconstructor
    from calibration.protocol import sample_coefficients
    from calibration.synthetic import Renderer, SyntheticSpec

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    modes, n_aberrations, exposures = 25, 4, 25
    rng = np.random.default_rng([SEED, 1])
    truths = sample_coefficients(modes, n_aberrations, rng, scale=1.0)
    truths *= 0.1 / np.linalg.norm(truths[:, 3:], axis=1, keepdims=True)
    spec = SyntheticSpec(n_modes=modes, count=n_aberrations, pupil_pixels=512)
    intensity = Renderer(spec)(truths).astype(np.float64) ** 2
    bound_model = PhaseDiversityModel(modes, 256, (128, 128), 0.25, dtype=torch.float64)
    rec = LbfgsReconstructor(modes, pupil_pixels=256)
    for photons in (1e4, 1e5, 1e6, 1e7):
        camera = CameraModel(
            photons=photons, background=2.0, read_noise=2.0, gain=1.0, bit_depth=24, peak_fraction=None
        )
        for a in range(n_aberrations):
            bound = crb_rms(
                bound_model,
                truths[a],
                spec.diversity,
                photons,
                background=2.0,
                read_noise=2.0,
                per_plane_pointing=not rec.shared_shift,
            )
            frames = np.stack(
                [camera.expose(intensity[a], np.random.default_rng([SEED, a, e])) for e in range(exposures)]
            )
            t0 = time.time()
            results = rec.reconstruct_batch(prepare_frames(frames, 0.25).frames, spec.diversity)
            est = np.array([r.coefficients for r in results])
            err = np.sqrt(np.mean(np.sum((est[:, 3:] - truths[a, 3:]) ** 2, axis=1)))
            row = {
                "crb": True,
                "pointing": "shared" if rec.shared_shift else "per plane",
                "photons": photons,
                "aberration": a,
                "exposures": exposures,
                "rms_error": float(err),
                "bound": bound,
                "ratio": float(err / bound),
                "seconds": (time.time() - t0) / exposures,
            }
            with out.open("a") as f:
                f.write(json.dumps(row) + "\n")
            print(
                f"photons {photons:g} aberration {a}: error {err:.3g} bound {bound:.3g} ratio {err / bound:.2f}",
                file=sys.stderr,
            )


def summary(args: argparse.Namespace) -> None:
    rows = [json.loads(ln) for ln in Path(args.out).read_text().splitlines() if ln.strip()]
    rng = np.random.default_rng(0)
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if "variant" in r:
            groups.setdefault((r["modes"], r["variant"], r["method"], r["objective"]), []).append(r)
    print(
        "| modes | data | method | objective | n | mean residual (95% CI) | median residual | median eff "
        "| eff > 0.99 | s/sample | warned |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    order = {v: i for i, v in enumerate(VARIANTS)}
    for key in sorted(groups, key=lambda k: (k[0], order.get(k[1], 99), k[2], k[3])):
        rs = groups[key]
        res = np.array([r["residual_rms"] for r in rs])
        eff = np.array([r["efficiency"] for r in rs])
        sec = np.array([r["seconds"] for r in rs])
        warned = np.mean([any("poor match" in w for w in r["warnings"]) for r in rs])
        lo, hi = _ci(res, np.mean, rng)
        print(
            f"| {key[0]} | {key[1]} | {key[2]} | {key[3]} | {len(rs)} | {res.mean():.2e} ({lo:.1e}-{hi:.1e}) "
            f"| {np.median(res):.2e} | {np.median(eff):.4f} | {np.mean(eff > 0.99):.2f} | {sec.mean():.3f} "
            f"| {warned:.2f} |"
        )
    crb = [r for r in rows if r.get("crb")]
    if crb:
        print("\n| photons per plane | aberrations x exposures | RMS error / CRB (each) | median bound (waves) |")
        print("|---|---|---|---|")
        for photons in sorted({r["photons"] for r in crb}):
            rs = [r for r in crb if r["photons"] == photons]
            ratios = " ".join(f"{r['ratio']:.2f}" for r in rs)
            print(
                f"| {photons:.0e} | {len(rs)} x {rs[0]['exposures']} | {ratios} | "
                f"{np.median([r['bound'] for r in rs]):.2e} |"
            )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", type=int, nargs="+", default=[25])
    p.add_argument("--count", type=int, help="samples per set (default 100 at 25 modes, else 50)")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument("--methods", nargs="+", default=["zero", "hybrid"], choices=["zero", "hybrid"])
    p.add_argument("--objectives", nargs="+", default=["frames", "ncc"], choices=["frames", "ncc"])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=str(DEFAULT_OUT))
    p.add_argument("--crb", action="store_true", help="the Cramer-Rao rows instead")
    p.add_argument("--summary", action="store_true")
    args = p.parse_args()
    if args.summary:
        summary(args)
    elif args.crb:
        run_crb(args)
    else:
        run(args)


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):  # as aoctl's entry points do; threads set in main
        main()
