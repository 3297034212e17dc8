"""Benchmark: L-BFGS on the paper protocol (zero init and best of K random starts).

Test sets are made on fixed seeds at 512 pixels across the pupil and cached in
bench/data/.  Every reconstructed sample is appended to a JSON-lines file as it finishes,
so an interrupted run resumes where it stopped.  `--summary` prints the Markdown table of
BENCHMARKS.md from that file (medians and means with 95 % bootstrap intervals).

    python bench/lbfgs_protocol.py --modes 25 50 100 --count 100 --workers 2
    python bench/lbfgs_protocol.py --summary
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from multiprocessing import get_context
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DATA = HERE / "data"
DEFAULT_OUT = HERE.parent / "out" / "bench" / "lbfgs_protocol.jsonl"


def test_set(modes: int, count: int, seed: int) -> Path:
    from calibration.dataset import save_npz
    from calibration.synthetic import SyntheticSpec, generate

    path = DATA / f"protocol_m{modes}_n{count}_s{seed}.npz"
    if not path.exists():
        save_npz(path, generate(SyntheticSpec(n_modes=modes, count=count, seed=seed, pupil_pixels=512)))
    return path


_worker: dict = {}


def _init_worker(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def _run(task: dict) -> dict:
    from aoctl.core.optics.metrics import efficiency, residual_rms, wavefront_rms
    from calibration.dataset import load_npz
    from calibration.lbfgs import LbfgsReconstructor

    key = (task["path"], task["modes"], task["objective"])
    if _worker.get("key") != key:
        data = load_npz(task["path"])
        _worker.update(
            key=key,
            data=data,
            amps=data.amplitudes(),
            rec=LbfgsReconstructor(task["modes"], shared_shift=task["objective"] == "shared"),
        )
    data, amps, rec = _worker["data"], _worker["amps"], _worker["rec"]
    lo, hi = task["samples"]
    init, starts = ("zero", 1) if task["method"] == "zero" else ("random", task["starts"])
    # sample i draws its random starts from seed 10000 + i, whatever the batch
    results = rec.reconstruct_batch(amps[lo:hi], data.diversity, init, starts, seed=10_000 + lo)
    out = []
    for i, r in zip(range(lo, hi), results, strict=True):
        truth = data.coefficients[i]
        out.append(
            {
                **{k: task[k] for k in ("modes", "method", "objective", "starts", "seed")},
                "sample": i,
                "batch": hi - lo,
                "residual_rms": float(residual_rms(r.coefficients, truth)),
                "efficiency": float(efficiency(r.coefficients, truth)),
                "rms_true": float(wavefront_rms(truth)),
                "seconds": r.seconds,
                "evaluations": r.evaluations,
            }
        )
    return out


def _done(out: Path) -> set[tuple]:
    if not out.exists():
        return set()
    keys = set()
    for line in out.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            keys.add((r["modes"], r["method"], r["objective"], r["sample"], r["seed"], r["starts"]))
    return keys


def _batches(indices: list[int], size: int) -> list[tuple[int, int]]:
    """Split sorted sample indices into [lo, hi) ranges of consecutive samples, at most `size` long."""
    out: list[tuple[int, int]] = []
    for i in indices:
        if out and out[-1][1] == i and i - out[-1][0] < size:
            out[-1] = (out[-1][0], i + 1)
        else:
            out.append((i, i + 1))
    return out


def run(args: argparse.Namespace) -> None:
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = _done(out)
    tasks = []
    for modes in args.modes:
        path = str(test_set(modes, args.count, args.seed))
        for objective in args.objectives:
            for method in args.methods:
                starts = 1 if method == "zero" else args.starts
                todo = [i for i in range(args.count) if (modes, method, objective, i, args.seed, starts) not in done]
                for lo, hi in _batches(todo, args.batch):
                    tasks.append(
                        {
                            "path": path,
                            "modes": modes,
                            "method": method,
                            "objective": objective,
                            "samples": (lo, hi),
                            "starts": starts,
                            "seed": args.seed,
                        }
                    )
    print(f"{len(tasks)} batches to run ({len(done)} samples already in {out})", file=sys.stderr)
    t0 = time.time()
    ctx = get_context("spawn")
    with ctx.Pool(args.workers, initializer=_init_worker, initargs=(args.threads,)) as pool, out.open("a") as f:
        for n, records in enumerate(pool.imap(_run, tasks, chunksize=1), 1):
            f.writelines(json.dumps(rec) + "\n" for rec in records)
            f.flush()
            if n % 10 == 0 or n == len(tasks):
                print(f"{n}/{len(tasks)} in {time.time() - t0:.0f} s", file=sys.stderr)


def _ci(values: np.ndarray, stat, rng: np.random.Generator, n_boot: int = 2000) -> tuple[float, float]:
    idx = rng.integers(0, len(values), (n_boot, len(values)))
    boot = stat(values[idx], axis=1)
    return float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))


def summary(args: argparse.Namespace) -> None:
    rows = [json.loads(line) for line in Path(args.out).read_text().splitlines() if line.strip()]
    rng = np.random.default_rng(0)
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["modes"], r["objective"], r["method"], r["starts"]), []).append(r)
    print(
        "| modes | objective | method | n | median residual (95% CI) | mean residual (95% CI) "
        "| eff > 0.99 | s/sample median (mean) | evaluations median |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for (modes, objective, method, starts), rs in sorted(groups.items()):
        res = np.array([r["residual_rms"] for r in rs])
        eff = np.array([r["efficiency"] for r in rs])
        sec = np.array([r["seconds"] for r in rs])
        ev = np.array([r["evaluations"] for r in rs])
        lo, hi = _ci(res, np.median, rng)
        mlo, mhi = _ci(res, np.mean, rng)
        frac = np.mean(eff > 0.99)
        half = 1.96 * np.sqrt(frac * (1 - frac) / len(eff))
        name = "zero init" if method == "zero" else f"{starts} x random"
        print(
            f"| {modes} | {objective} | {name} | {len(rs)} | {np.median(res):.2e} ({lo:.1e}-{hi:.1e}) "
            f"| {res.mean():.2e} ({mlo:.1e}-{mhi:.1e}) | {frac:.2f} +- {half:.2f} "
            f"| {np.median(sec):.2f} ({sec.mean():.2f}) | {int(np.median(ev))} |"
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", type=int, nargs="+", default=[25, 50, 100])
    p.add_argument("--count", type=int, default=100)
    p.add_argument("--seed", type=int, default=2026)
    p.add_argument("--starts", type=int, default=10)
    p.add_argument("--methods", nargs="+", default=["zero", "random"], choices=["zero", "random"])
    p.add_argument("--objectives", nargs="+", default=["shared", "per-plane"], choices=["shared", "per-plane"])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--batch", type=int, default=4, help="samples per batch (all their starts at once)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per worker")
    p.add_argument("--out", default=str(DEFAULT_OUT))
    p.add_argument("--summary", action="store_true")
    args = p.parse_args()
    if args.summary:
        print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores", file=sys.stderr)
        summary(args)
    else:
        run(args)


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):  # as aoctl's entry points do; threads set in main
        main()
