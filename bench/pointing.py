"""Benchmark: camera frames whose planes do not share pointing, against the same samples co-pointed.

Test sets follow the paper protocol (Rodimkov et al., 3 planes at -0.5/0/+0.5 waves of Z_4,
128 x 128 frames at 0.25 lambda F/D), made at 512 pupil samples across, with the pointing:
- `co`: all planes at one position, moved together by up to +-7 px (one shared tip/tilt);
- `sub`: the same, and each plane moved on its own, uniform in +-1 lambda F/D (+-4 px) per axis;
- `whole`: the same, each plane moved on its own by whole pixels, up to +-3 px per axis.
The same aberrations and noise draws serve the three pointings, so rows compare like with like.
Cameras: `clean` (noiseless |E|^2), `b12_p1e6` and `b8_p1e5` (B bits, P photo-electrons per
plane, read noise 3 e-, background 20 e- per pixel, peak at 80 % of full scale, rounding).
Every sample is appended to a JSON-lines file as it finishes (resumable); `--summary` prints
the table.  Seeds: 2031 reports; 2030 is the tuning seed (the pointing start was chosen there).

    python bench/pointing.py --seed 2031 --modes 25 --count 60            # every camera and pointing
    python bench/pointing.py --seed 2031 --modes 50 --count 30 --cameras clean b12_p1e6
    python bench/pointing.py --seed 2031 --modes 100 --count 20 --cameras clean
    python bench/pointing.py --seed 2031 --modes 25 --count 60 --cameras clean b8_p1e5 --shared-shift  # before
    python bench/pointing.py --seed 2030 --modes 25 --count 24 --cameras clean b8_p1e5 --pointings sub whole \
        --start zero                                                     # the tuning of the pointing start
    python bench/pointing.py --summary
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE.parent / "out" / "bench" / "pointing.jsonl"
POINTINGS = ("co", "sub", "whole")
CAMERAS = ("clean", "b12_p1e6", "b8_p1e5")
COMMON_PX, SUB_PX, WHOLE_PX = 7.0, 4.0, 3


def pointing_px(pointing: str, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3, 2) spot positions (rows, cols) in pixels of each plane."""
    common = rng.uniform(-COMMON_PX, COMMON_PX, (count, 1, 2))
    own = {
        "co": np.zeros((count, 3, 2)),
        "sub": rng.uniform(-SUB_PX, SUB_PX, (count, 3, 2)),
        "whole": rng.integers(-WHOLE_PX, WHOLE_PX + 1, (count, 3, 2)).astype(float),
    }[pointing]
    return common + own


def test_set(modes: int, count: int, seed: int, pointing: str, camera: str):
    """A PhaseDiversitySet of intensities and the true positions (count, 3, 2) in pixels."""
    import torch

    from aoctl.core.optics.camera import CameraModel
    from aoctl.core.optics.imaging import PhaseDiversityModel
    from calibration.dataset import PhaseDiversitySet
    from calibration.frame_objective import tilt_per_pixel
    from calibration.protocol import sample_coefficients

    rng = np.random.default_rng([seed, modes])
    truth = sample_coefficients(modes, count, rng)
    shift = pointing_px(pointing, count, np.random.default_rng([seed, modes, 1]))  # common part alike for all
    tilt = np.stack([shift[..., 1], shift[..., 0]], axis=-1) * tilt_per_pixel(0.25)
    model = PhaseDiversityModel(modes, 512, (128, 128), 0.25)
    diversity = (-0.5, 0.0, 0.5)
    with torch.no_grad():
        intensity = np.concatenate(
            [
                model.intensity(torch.as_tensor(truth[lo : lo + 8]), diversity, torch.as_tensor(tilt[lo : lo + 8]))
                .double()
                .numpy()
                for lo in range(0, count, 8)
            ]
        )
    if camera == "clean":
        images, saturation = intensity, None
    else:
        bits, photons = camera.split("_")
        cam = CameraModel(photons=float(photons[1:]), background=20.0, read_noise=3.0, bit_depth=int(bits[1:]))
        images = np.stack(
            [cam.expose(intensity[s], np.random.default_rng([seed, modes, 2, s])) for s in range(count)]
        ).astype(np.uint16)
        saturation = float(cam.full_scale)
    data = PhaseDiversitySet(
        images=images,
        diversity=diversity,
        pixel_scale=0.25,
        kind="intensity",
        coefficients=truth,
        saturation=saturation,
    )
    return data, shift


def _done(out: Path) -> set[tuple]:
    if not out.exists():
        return set()
    rows = (json.loads(ln) for ln in out.read_text().splitlines() if ln.strip())
    return {(r["seed"], r["modes"], r["camera"], r["pointing"], r["method"], r["start"], r["sample"]) for r in rows}


def run(args: argparse.Namespace) -> None:
    import torch

    from aoctl.core.optics.metrics import efficiency, residual_rms
    from calibration.reconstruct import make_reconstructor, pointing_spread, prepared_input
    from calibration.settings import ReconstructionOptions

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = _done(out)
    method = args.method + ("-shared" if args.method_shared else "")
    for modes in args.modes:
        for camera in args.cameras:
            for pointing in args.pointings:
                key = (args.seed, modes, camera, pointing, method, args.start)
                todo = [i for i in range(args.count) if (*key, i) not in done]
                if not todo:
                    continue
                data, shift = test_set(modes, args.count, args.seed, pointing, camera)
                inputs, notes = prepared_input(data, "frames")
                settings = ReconstructionOptions(
                    modes=modes, method=args.method, objective="frames", shared_shift=args.method_shared, seed=10_000
                )
                rec = make_reconstructor(settings, data.shape, data.pixel_scale, data.diversity)
                print(f"{modes} modes {camera} {pointing}: {len(todo)} samples", file=sys.stderr)
                for lo in range(0, len(todo), args.batch):
                    idx = todo[lo : lo + args.batch]
                    t0 = time.perf_counter()
                    results = _run(rec, inputs[idx], idx[0], args.start)
                    seconds = (time.perf_counter() - t0) / len(idx)
                    with out.open("a") as f:
                        for i, r in zip(idx, results, strict=True):
                            truth = data.coefficients[i]
                            fitted = None if r.shift_px is None else np.asarray(r.shift_px)
                            row = {
                                "seed": args.seed,
                                "modes": modes,
                                "camera": camera,
                                "pointing": pointing,
                                "method": method,
                                "start": args.start,
                                "sample": i,
                                "residual_rms": float(residual_rms(r.coefficients, truth)),
                                "efficiency": float(efficiency(r.coefficients, truth)),
                                "seconds": seconds,
                                "position_error_px": None if fitted is None else float(np.abs(fitted - shift[i]).max()),
                                "spread_px": None if fitted is None else pointing_spread(fitted),
                            }
                            f.write(json.dumps(row) + "\n")


def _run(rec, batch, first: int, start: str):
    """The reconstructor on one batch; `start` zero puts every plane's pointing start on the axis."""
    if start == "centroid":
        return rec(batch, first)
    from calibration import lbfgs

    original = lbfgs.pointing_start
    lbfgs.pointing_start = lambda frames, pixel_scale: np.zeros((len(frames), frames.images.shape[1], 2))
    try:
        return rec(batch, first)
    finally:
        lbfgs.pointing_start = original


def summary(args: argparse.Namespace) -> None:
    rows = [json.loads(ln) for ln in Path(args.out).read_text().splitlines() if ln.strip()]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["seed"], r["modes"], r["camera"], r["method"], r["start"], r["pointing"]), []).append(r)
    print(
        "| seed | modes | camera | method | pointing start | planes | n | mean residual | median | "
        "eff > 0.99 | median eff | position error p90 (px) | s/sample |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    order = {p: i for i, p in enumerate(POINTINGS)}
    for key in sorted(groups, key=lambda k: (k[0], k[1], CAMERAS.index(k[2]), k[3], k[4], order[k[5]])):
        rs = groups[key]
        res = np.array([r["residual_rms"] for r in rs])
        eff = np.array([r["efficiency"] for r in rs])
        pos = [r["position_error_px"] for r in rs if r["position_error_px"] is not None]
        print(
            f"| {key[0]} | {key[1]} | {key[2]} | {key[3]} | {key[4]} | {key[5]} | {len(rs)} | {res.mean():.2e} "
            f"| {np.median(res):.2e} | {np.mean(eff > 0.99):.0%} | {np.median(eff):.4f} "
            f"| {np.percentile(pos, 90) if pos else float('nan'):.3f} | {np.mean([r['seconds'] for r in rs]):.3f} |"
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", type=int, nargs="+", default=[25])
    p.add_argument("--count", type=int, default=60)
    p.add_argument("--seed", type=int, default=2031)
    p.add_argument("--cameras", nargs="+", default=list(CAMERAS), choices=CAMERAS)
    p.add_argument("--pointings", nargs="+", default=list(POINTINGS), choices=POINTINGS)
    p.add_argument("--method", default="hybrid", choices=["hybrid", "lbfgs", "misell"])
    p.add_argument("--shared-shift", dest="method_shared", action="store_true", help="the old shared pointing")
    p.add_argument("--start", default="centroid", choices=["centroid", "zero"], help="each plane's pointing start")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=str(DEFAULT_OUT))
    p.add_argument("--summary", action="store_true")
    args = p.parse_args()
    if args.summary:
        summary(args)
    else:
        run(args)


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):
        main()
