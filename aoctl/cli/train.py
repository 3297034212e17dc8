"""`aoctl train`: train (or resume) the U-Net first guess in a run directory."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from aoctl.core.errors import InputError

FLAGS = {  # flag -> (settings path, type, help)
    "--modes": (("data", "modes"), int, "Noll modes of the protocol"),
    "--pupil-pixels": (("data", "pupil_pixels"), int, "pupil sampling the training images are rendered at"),
    "--pixel-scale": (("data", "pixel_scale"), float, "lambda F/D per pixel"),
    "--width": (("network", "base_channels"), int, "channels of the first encoder block (paper size: 64)"),
    "--size": (("network", "size"), int, "image side in pixels (multiple of 32)"),
    "--capacity": (("buffer", "capacity"), int, "circular buffer samples"),
    "--chunk": (("buffer", "chunk"), int, "samples per generator write"),
    "--producers": (("buffer", "producers"), int, "generator processes"),
    "--refresh": (("buffer", "refresh_chunks_per_step"), float, "new chunks per optimiser step"),
    "--steps": (("steps",), int, "optimiser steps in all (may be changed when resuming)"),
    "--batch-size": (("batch_size",), int, "samples per step (split over ranks under torchrun)"),
    "--lr": (("learning_rate",), float, "Adam learning rate"),
    "--seed": (("seed",), int, "seed of weights, data and batches"),
    "--validation-count": (("validation_count",), int, "samples in the fixed validation set"),
    "--validate-every": (("validate_every",), int, "steps between validations"),
    "--checkpoint-every": (("checkpoint_every",), int, "steps between checkpoints"),
    "--device": (("device",), str, "cpu or cuda"),
    "--threads": (("threads",), int, "torch threads of the trainer"),
    "--init-weights": (("init_weights",), str, "start from this model.pt or checkpoint.pt (fine-tuning)"),
}


def add_parser(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train the U-Net first guess (resumes if RUN_DIR holds a run)",
        description="Train the paper's U-Net on synthetic data from a circular buffer. Settings come from "
        "--settings TOML, then flags; a RUN_DIR that holds a run resumes it from its last checkpoint. "
        "Multi-GPU: torchrun --nproc-per-node N -m aoctl train RUN_DIR --device cuda.",
    )
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--settings", help="training settings TOML (see calibration/models/*.toml)")
    for flag, (_, typ, text) in FLAGS.items():
        p.add_argument(flag, type=typ, help=text)
    p.add_argument("--no-augment", action="store_true", help="train on clean amplitudes")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument(
        "--export", action="store_true", help="write model.pt + model.json from the last checkpoint, do not train"
    )


def _settings(args: argparse.Namespace):
    from calibration.training.settings import load_settings, validate_settings

    base = load_settings(args.settings).model_dump() if args.settings else {}
    run_dir = Path(args.run_dir)
    if not args.settings and (run_dir / "settings.toml").exists():
        base = load_settings(run_dir / "settings.toml").model_dump()
    given = False
    for flag, (path, _, _) in FLAGS.items():
        value = getattr(args, flag.lstrip("-").replace("-", "_"))
        if value is None:
            continue
        given = True
        node = base
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = value
    if args.no_augment:
        base["augment"], given = False, True
    if not (args.settings or given) and (run_dir / "settings.toml").exists():
        return None  # plain resume
    return validate_settings(base, "training settings")


def cmd_train(args: argparse.Namespace) -> int:
    from calibration.training.trainer import Trainer, TrainingInterrupted

    run_dir = Path(args.run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise InputError(f"{run_dir}: not a directory")
    if args.export and not (run_dir / "checkpoint.pt").exists():  # before the trainer makes the folder
        raise InputError(f"{run_dir}: no checkpoint to export")
    settings = _settings(args)
    if not args.quiet:
        print(f"preparing {run_dir}: the network and its validation set", file=sys.stderr, flush=True)
    trainer = Trainer(run_dir, settings, progress=not args.quiet)
    resumed = trainer.step
    if args.export:
        if not resumed:
            raise InputError(f"{run_dir}: no checkpoint to export")
        path = trainer.export(trainer.validation_figures())
        print(f"exported step {resumed}: {path} (card: {path.with_suffix('.json')})", file=sys.stderr)
        return 0
    if resumed and trainer.dist.main:
        print(f"resuming {run_dir} at step {resumed}/{trainer.settings.steps}", file=sys.stderr)
    try:
        figures = trainer.run()
    except TrainingInterrupted as e:
        if trainer.dist.main:
            print(f"aoctl: {e}; `aoctl train {run_dir}` resumes at step {e.step}", file=sys.stderr)
        return 130
    if trainer.dist.main:
        summary = ", ".join(f"{k} {v:.4g}" for k, v in figures.items())
        print(f"trained {trainer.step} steps ({trainer.samples_seen} samples); {summary}", file=sys.stderr)
        if trainer.step >= trainer.settings.steps:
            print(f"model: {run_dir / 'model.pt'} (card: {run_dir / 'model.json'})", file=sys.stderr)
    return 0
