"""Benchmark: the paper's Table 1 and figure 5 (Net, L-BFGS zero init, L-BFGS 10 x random, Hybrid).

Test sets are the paper protocol on fixed seeds, made at 512 pixels across the pupil and
cached in bench/data/.  The noisy variant is the same set seen by an 8-bit camera (photon
and read noise, a background) and moved by up to +-3 pixels.  Every sample is appended to a
JSON-lines file as it finishes, so an interrupted run resumes; `--summary` prints the table
(means and medians with 95 % bootstrap intervals) and writes the efficiency-vs-input-RMS
scatter with a 50-point moving average as PNG (figure 5).  `--objective frames` fits the
same sets as intensities with the frame objective (|E|^2: a noiseless camera), the
default for intensity data (docs/frames.md); its rows read "clean-frames".

    python bench/table1.py --modes 25 --count 200 --methods net zero random hybrid
    python bench/table1.py --modes 25 --count 100 --variant noisy
    python bench/table1.py --modes 50 100 --count 100 --seed 2026 --methods misell hybrid
    python bench/table1.py --modes 50 --count 100 --seed 2026 --objective frames --methods zero hybrid
    python bench/table1.py --modes 100 --count 50 --seed 2042 --objective frames --methods hybrid oracle
    python bench/table1.py --summary

`oracle` is the hybrid started from the truth plus 0.1 waves RMS of error (about the paper's
network's): what the search makes of a first guess as good as a GPU-trained network's.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from lbfgs_protocol import _ci

HERE = Path(__file__).resolve().parent
DATA = HERE / "data"
RESULTS = HERE.parent / "out" / "bench"
DEFAULT_OUT = RESULTS / "table1.jsonl"
METHODS = ("net", "zero", "random", "misell", "hybrid", "oracle")
ORACLE_WAVES = 0.1  # the oracle's guess: the truth plus this much error, about the paper's network's
NAMES = {
    "net": "Net",
    "zero": "L-BFGS (zero init)",
    "random": "L-BFGS (10 x random)",
    "misell": "L-BFGS + Misell, no network",
    "hybrid": "Hybrid",
    "oracle": f"Hybrid from the truth + {ORACLE_WAVES} waves",
}
PAPER = {  # Table 1: mean residual RMS (waves), seconds per sample
    25: {"net": (6.05e-2, 0.05), "zero": (2.45e-1, 3.08), "random": (7.82e-2, 38.43), "hybrid": (1.33e-2, 1.17)},
    50: {"net": (6.68e-2, 0.05), "zero": (3.59e-1, 3.68), "random": (3.10e-1, 65.25), "hybrid": (9.56e-3, 1.36)},
    100: {"net": (1.09e-1, 0.05), "zero": (4.91e-1, 6.61), "random": (5.35e-1, 105.16), "hybrid": (3.16e-2, 2.70)},
}


def test_set(modes: int, count: int, seed: int, variant: str) -> Path:
    from aoctl.core.optics.camera import CameraModel
    from calibration.dataset import save_npz
    from calibration.synthetic import SyntheticSpec, generate

    path = DATA / f"table1_{variant}_m{modes}_n{count}_s{seed}.npz"
    if path.exists():
        return path
    camera = CameraModel(photons=3e6, background=2.0, read_noise=2.0, bit_depth=8) if variant == "noisy" else None
    data = generate(SyntheticSpec(n_modes=modes, count=count, seed=seed, pupil_pixels=512, camera=camera))
    if variant == "noisy":  # the beam wanders on the camera: integer shifts of up to 3 pixels
        rng = np.random.default_rng([seed, 7])
        for s in range(count):
            dy, dx = rng.integers(-3, 4, 2)
            data.images[s] = np.roll(data.images[s], (int(dy), int(dx)), axis=(-2, -1))
    save_npz(path, data)
    return path


def oracle_guesses(truth: np.ndarray, seed: int, waves: float = ORACLE_WAVES) -> np.ndarray:
    """(S, M) the truth plus an error of `waves` RMS, shaped as the protocol (1 / n_j per mode)."""
    from calibration.protocol import radial_orders

    rng = np.random.default_rng([seed, 35])
    error = rng.standard_normal(truth.shape) / np.maximum(radial_orders(truth.shape[1]), 1)
    error[:, :3] = 0.0
    error *= waves / np.sqrt(np.sum(error**2, axis=1, keepdims=True))
    return truth + error


def _reconstructor(method: str, modes: int, data, seed: int):
    """f(inputs, indices) -> reconstructions of those samples."""
    from calibration.hybrid import HybridOptions, HybridReconstructor, NetworkReconstructor
    from calibration.lbfgs import LbfgsReconstructor
    from calibration.network import TrainedNetwork, resolve_model_path

    lbfgs = LbfgsReconstructor(modes, shape=data.shape, pixel_scale=data.pixel_scale)
    if method in ("zero", "random"):
        init, starts = ("zero", 1) if method == "zero" else ("random", 10)
        return lambda a, idx: lbfgs.reconstruct_batch(a, data.diversity, init, starts, seed=10_000 + idx[0])
    if method == "misell":
        staged = HybridReconstructor(None, lbfgs, data.pixel_scale, HybridOptions(seed=10_000))
        return lambda a, idx: staged.reconstruct_batch(a, data.diversity, seed_offset=idx[0])
    network = TrainedNetwork(resolve_model_path(None, modes))
    if method == "net":
        net = NetworkReconstructor(network, modes, data.pixel_scale)
        return lambda a, idx: net.reconstruct_batch(a, data.diversity)
    hybrid = HybridReconstructor(network, lbfgs, data.pixel_scale, HybridOptions(seed=10_000))
    if method == "oracle":
        guesses = oracle_guesses(data.coefficients, seed)
        return lambda a, idx: hybrid.reconstruct_batch(a, data.diversity, seed_offset=idx[0], guess=guesses[idx])
    return lambda a, idx: hybrid.reconstruct_batch(a, data.diversity, seed_offset=idx[0])


def _done(out: Path) -> set[tuple]:
    if not out.exists():
        return set()
    rows = (json.loads(ln) for ln in out.read_text().splitlines() if ln.strip())
    return {(r["variant"], r.get("objective", "ncc"), r["modes"], r["method"], r["seed"], r["sample"]) for r in rows}


def _inputs(data, objective: str):
    """What the objective takes: the NCC normalised amplitudes, the frame objective recorded frames.

    For the frame objective the set is seen as intensities (|E|^2, or the noisy camera's
    frames): a noiseless camera for the clean variant.
    """
    from calibration.dataset import PhaseDiversitySet
    from calibration.reconstruct import prepared_input

    amps = data.amplitudes()
    if objective == "ncc":
        return amps
    images = amps.astype(np.float64) ** 2 if data.kind == "amplitude" else data.images
    seen = PhaseDiversitySet(images=images, diversity=data.diversity, pixel_scale=data.pixel_scale, kind="intensity")
    return prepared_input(seen, "frames")[0]


def run(args: argparse.Namespace) -> None:
    import torch

    from aoctl.core.optics.metrics import efficiency, residual_rms, wavefront_rms
    from calibration.dataset import load_npz
    from calibration.quality import matched

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = _done(out)
    for modes in args.modes:
        data = load_npz(test_set(modes, args.count, args.seed, args.variant))
        inputs = _inputs(data, args.objective)
        for method in args.methods:
            key = (args.variant, args.objective, modes, method, args.seed)
            todo = [i for i in range(args.count) if (*key, i) not in done]
            if not todo:
                continue
            rec = _reconstructor(method, modes, data, args.seed)
            print(f"{args.variant} {modes} modes, {method}/{args.objective}: {len(todo)} samples", file=sys.stderr)
            t0 = time.time()
            with out.open("a") as f:
                for lo in range(0, len(todo), args.batch):
                    idx = todo[lo : lo + args.batch]
                    results = rec(inputs[idx], idx)
                    for i, r in zip(idx, results, strict=True):
                        truth = data.coefficients[i]
                        row = {
                            "variant": args.variant,
                            "objective": args.objective,
                            "modes": modes,
                            "method": method,
                            "seed": args.seed,
                            "sample": i,
                            "batch": len(idx),
                            "residual_rms": float(residual_rms(r.coefficients, truth)),
                            "efficiency": float(efficiency(r.coefficients, truth)),
                            "rms_true": float(wavefront_rms(truth)),
                            "seconds": r.seconds,
                            "evaluations": r.evaluations,
                            "start": r.start,
                            "stage": r.stage if np.isfinite(r.objective) else None,
                            "matched": matched(r, len(data.diversity)),
                            "pupil_pixels": r.pupil_pixels,
                        }
                        f.write(json.dumps(row) + "\n")
                    f.flush()
            print(f"  {time.time() - t0:.0f} s", file=sys.stderr)


def _figure(groups: dict, variant: str, modes: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for method in METHODS:
        rs = groups.get((variant, modes, method))
        if not rs:
            continue
        x = np.array([r["rms_true"] for r in rs])
        y = np.array([r["efficiency"] for r in rs])
        order = np.argsort(x)
        pts = ax.scatter(x, np.clip(y, -1, 1.05), s=6, alpha=0.35)
        w = min(50, len(x))
        avg = np.convolve(np.clip(y[order], -1, 1.05), np.ones(w) / w, mode="valid")
        ax.plot(x[order][w - 1 :], avg, color=pts.get_facecolor()[0][:3], lw=2, label=NAMES[method])
    ax.set(xlabel="input wavefront RMS (waves)", ylabel="efficiency (clipped to [-1, 1.05])")
    ax.set_title(f"{modes} modes, {variant} data; lines: moving average of 50")
    ax.axhline(0.99, color="grey", lw=0.5, ls="--")
    ax.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _detector(groups: dict, key) -> None:
    """How well `matched` (quality.matched) tells a failure (efficiency <= 0.99) from a success, and which
    search stage gave the answers, where the rows record them."""
    lines = []
    for (variant, modes, method, seed), rs in sorted(groups.items(), key=key):
        rs = [r for r in rs if r.get("matched") is not None]
        if not rs:
            continue
        failed = [r for r in rs if r["efficiency"] <= 0.99]
        good = [r for r in rs if r["efficiency"] > 0.99]
        caught = sum(not r["matched"] for r in failed)
        alarms = sum(not r["matched"] for r in good)
        stages = {}
        for r in rs:
            stages[r.get("stage")] = stages.get(r.get("stage"), 0) + 1
        won = ", ".join(f"{k} {v}" for k, v in sorted(stages.items(), key=lambda kv: str(kv[0])))
        lines.append(
            f"| {variant} | {seed} | {modes} | {NAMES[method]} | {len(rs)} | {caught} of {len(failed)} "
            f"| {alarms} of {len(good)} | {won} |"
        )
    if lines:
        print()
        print("| data | seed | modes | method | n | failures not matched | successes not matched | answer's stage |")
        print("|---|---|---|---|---|---|---|---|")
        print("\n".join(lines))


def summary(args: argparse.Namespace) -> None:
    rows = [json.loads(ln) for ln in Path(args.out).read_text().splitlines() if ln.strip()]
    rng = np.random.default_rng(0)
    groups: dict[tuple, list[dict]] = {}
    for r in rows:  # one file may hold several seeds: each is its own table row
        objective = r.get("objective", "ncc")  # rows before the frame objective are all NCC
        data = r["variant"] if objective == "ncc" else f"{r['variant']}-{objective}"
        groups.setdefault((data, r["modes"], r["method"], r["seed"]), []).append(r)
    print(
        "| data | seed | modes | method | n | mean residual (95% CI) | median residual (95% CI) | s/sample mean "
        "(median) | eff > 0.99 | eff < 0.9 at input < 0.6 waves | median eff | paper mean, s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    order = {m: i for i, m in enumerate(METHODS)}
    key = lambda kv: (kv[0][0], kv[0][3], kv[0][1], order[kv[0][2]])  # noqa: E731
    for (variant, modes, method, seed), rs in sorted(groups.items(), key=key):
        res = np.array([r["residual_rms"] for r in rs])
        eff = np.array([r["efficiency"] for r in rs])
        sec = np.array([r["seconds"] for r in rs])
        rms = np.array([r["rms_true"] for r in rs])
        mlo, mhi = _ci(res, np.mean, rng)
        dlo, dhi = _ci(res, np.median, rng)
        frac = np.mean(eff > 0.99)
        half = 1.96 * np.sqrt(frac * (1 - frac) / len(eff))
        low = eff[rms < 0.6]
        bad = np.mean(low < 0.9) if len(low) else float("nan")
        paper = PAPER.get(modes, {}).get(method)
        ref = f"{paper[0]:.2e}, {paper[1]:.2f}" if paper and variant.startswith("clean") else ""
        print(
            f"| {variant} | {seed} | {modes} | {NAMES[method]} | {len(rs)} | {res.mean():.2e} ({mlo:.1e}-{mhi:.1e}) "
            f"| {np.median(res):.2e} ({dlo:.1e}-{dhi:.1e}) | {sec.mean():.3f} ({np.median(sec):.3f}) "
            f"| {frac:.2f} +- {half:.2f} | {bad:.3f} ({len(low)}) | {np.median(eff):.4f} | {ref} |"
        )
    _detector(groups, key)
    prefix = "" if Path(args.out).resolve() == DEFAULT_OUT else f"{Path(args.out).stem}_"
    for variant, modes, seed in sorted({(v, m, sd) for v, m, _, sd in groups}):
        path = RESULTS / f"fig5_{prefix}{variant}_m{modes}_s{seed}.png"
        _figure({k[:3]: v for k, v in groups.items() if k[3] == seed}, variant, modes, path)
        print(f"figure: {path.relative_to(HERE.parent)}", file=sys.stderr)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", type=int, nargs="+", default=[25])
    p.add_argument("--count", type=int, default=200)
    p.add_argument("--seed", type=int, default=2027)
    p.add_argument("--variant", choices=["clean", "noisy"], default="clean")
    p.add_argument(
        "--objective", choices=["ncc", "frames"], default="ncc", help="ncc: the paper's; frames: as intensities"
    )
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--batch", type=int, default=8, help="samples per batch")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=str(DEFAULT_OUT))
    p.add_argument("--summary", action="store_true")
    args = p.parse_args()
    if args.summary:
        print(f"machine: {os.cpu_count()} cores", file=sys.stderr)
        summary(args)
    else:
        run(args)


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):  # as aoctl's entry points do; threads set in main
        main()
