"""`aoctl` command line: calibration, the daemon and its clients, demo, data sets, training, reconstruction.

Errors the user can fix print one line on stderr and exit 2 (bad input or usage); anything
unexpected prints one line and exits 70, and `--debug` shows its traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from pydantic import ValidationError

from aoctl import __version__
from aoctl.core.errors import AoctlError, InputError, describe_validation_error

from . import calibrate, cameras, check_bench, daemon, grab, train
from .common import say, with_flags

if TYPE_CHECKING:
    from aoctl.config import Config
    from calibration.settings import ReconstructionOptions

EXIT_INPUT, EXIT_INTERNAL = 2, 70
CLIENT_VERBS = ("status", "loop", "watch", "send", "history", "bridge")  # they read [daemon] only: a fast start


def _add_reconstruction_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--modes", type=int, help="Noll modes j = 1..N (default [reconstruction] modes)")
    p.add_argument(
        "--method",
        choices=["auto", "lbfgs", "nn", "hybrid", "misell"],
        help="reconstruction method (default [reconstruction] method, auto: hybrid where a network serves the modes)",
    )
    p.add_argument(
        "--objective",
        choices=["auto", "frames", "ncc"],
        help="frames: model the recorded frames; ncc: the paper's NCC of preprocessed amplitudes "
        "(default auto: frames for intensities, ncc for amplitudes)",
    )
    p.add_argument("--init", choices=["zero", "random"], help="L-BFGS starting point")
    p.add_argument("--starts", type=int, help="best of K L-BFGS starts")
    shift = p.add_mutually_exclusive_group()
    shift.add_argument(
        "--shared-shift",
        dest="shared_shift",
        action="store_true",
        default=None,
        help="all planes at one pointing: only for planes known to share it",
    )
    shift.add_argument(
        "--per-plane-shift",
        dest="shared_shift",
        action="store_false",
        help="each plane at its own sub-pixel pointing (default): the beam moves between exposures",
    )
    p.add_argument("--pupil-pixels", type=int, help="model pupil sampling (default: by mode count)")
    p.add_argument("--fourier", dest="method_fourier", choices=["mft", "fft"], help="propagation path")
    p.add_argument("--dtype", choices=["float32", "float64"])
    p.add_argument(
        "--threads", type=int, help="torch threads for this command (default [process] torch_threads: 1, measured)"
    )
    p.add_argument("--device", help="cpu, cuda or cuda:N")
    p.add_argument("--max-iter", type=int, help="L-BFGS iterations per start")
    p.add_argument("--seed", type=int, help="seed of random starts")
    p.add_argument("--model", help="network for nn/hybrid: shipped name (unet25) or NAME.pt (default: by --modes)")
    p.add_argument("--fallback-starts", type=int, help="hybrid: extra starts where the network start fits poorly")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="aoctl", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"aoctl {__version__}")
    parser.add_argument("--config", help="configuration file (default: $AOCTL_CONFIG, else built-in defaults)")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of unexpected errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = sub.add_parser("demo", help="make one phase-diversity triplet on the simulated bench and reconstruct it")
    _add_reconstruction_flags(demo)
    demo.add_argument(
        "--scale", type=float, default=0.3, help="the protocol's s (0..1): strength of the aberration (default 0.3)"
    )
    demo.add_argument("--sample-seed", type=int, default=1, help="seed of the aberration")
    demo.add_argument("--json", action="store_true")

    ds = sub.add_parser("dataset", help="synthetic data sets")
    ds_sub = ds.add_subparsers(dest="dataset_command", required=True, metavar="ACTION")
    gen = ds_sub.add_parser("generate", help="generate a paper-protocol set into an .npz")
    gen.add_argument("out", metavar="OUT.npz")
    gen.add_argument("--modes", type=int, required=True)
    gen.add_argument("--count", type=int, required=True)
    gen.add_argument("--seed", type=int, required=True)
    gen.add_argument("--pupil-pixels", type=int, help="pupil sampling of the generator (default 512)")
    gen.add_argument("--size", type=int, help="focal image side in pixels (default 128)")
    gen.add_argument("--pixel-scale", type=float, help="lambda F/D per pixel (default 0.25)")
    gen.add_argument("--diversity", type=float, nargs="+", help="waves of Z_4 per plane (default -0.5 0 0.5)")
    gen.add_argument("--augment", type=float, metavar="R", help="the paper's augmentations at strength R (0..1)")
    cam = gen.add_argument_group("camera model (any of these writes intensity frames in ADU)")
    cam.add_argument("--photons", type=float, help="total photo-electrons per frame")
    cam.add_argument("--read-noise", type=float, help="electrons RMS per pixel")
    cam.add_argument("--background", type=float, help="electrons per pixel")
    cam.add_argument("--bits", type=int, help="bit depth")
    cam.add_argument("--peak-fraction", type=float, help="noiseless peak / full scale (above 1 saturates)")

    rec = sub.add_parser("reconstruct", help="reconstruct Noll coefficients from recorded or synthetic frames")
    rec.add_argument(
        "inputs",
        nargs="+",
        metavar="INPUT",
        help="an .npz (images, diversity, pixel_scale[, kind]) or one TIFF/PNG per plane",
    )
    _add_reconstruction_flags(rec)
    rec.add_argument("--diversity", type=float, nargs="+", help="waves of Z_4 per image file")
    rec.add_argument("--pixel-scale", type=float, help="lambda F/D per pixel, for image files")
    rec.add_argument("--kind", choices=["intensity", "amplitude"], help="what image files hold (default intensity)")
    rec.add_argument(
        "--saturation", type=float, metavar="ADU", help="the camera's full scale: pixels at or above are masked"
    )
    rec.add_argument("--gain", type=float, help="camera gain, electrons per ADU (default: noise from the frames)")
    rec.add_argument("--read-noise", type=float, help="camera read noise, electrons RMS (with --gain)")
    rec.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    rec.add_argument("--map", metavar="PNG", help="write the samples' wavefront maps (the first 12) to this PNG")
    train.add_parser(sub)
    calibrate.add_parser(sub)
    calibrate.add_report_parser(sub)
    cameras.add_parser(sub)
    grab.add_parser(sub)
    check_bench.add_parser(sub)
    daemon.add_parsers(sub)
    return parser


def _reconstruction_settings(args: argparse.Namespace, config: Config) -> ReconstructionOptions:
    keys = (
        "modes",
        "method",
        "objective",
        "init",
        "starts",
        "shared_shift",
        "pupil_pixels",
        "method_fourier",
        "dtype",
        "device",
        "max_iter",
        "seed",
        "model",
        "fallback_starts",
    )
    from calibration.settings import ReconstructionOptions

    return with_flags(ReconstructionOptions.of(config.reconstruction), args, keys)


def cmd_reconstruct(args: argparse.Namespace, config: Config) -> int:
    from calibration.dataset import from_image_files, load_npz
    from calibration.frames import CameraNoise
    from calibration.reconstruct import reconstruct_set

    settings = _reconstruction_settings(args, config)
    camera = _camera_noise(args, CameraNoise)
    if len(args.inputs) == 1 and args.inputs[0].lower().endswith(".npz"):
        if args.diversity is not None or args.pixel_scale is not None or args.kind is not None:
            raise InputError("--diversity, --pixel-scale and --kind are for image files; an .npz carries its own")
        data = load_npz(args.inputs[0])
    else:
        if any(p.lower().endswith(".npz") for p in args.inputs):
            raise InputError("give one .npz, or one image file per plane, not both")
        if args.diversity is None or args.pixel_scale is None:
            raise InputError("image files need --diversity (one value per file) and --pixel-scale")
        data = from_image_files(args.inputs, args.diversity, args.pixel_scale, args.kind or "intensity")
    from aoctl.core.progress import StepProgress

    from .reconstruction_output import check_map_path, coefficient_table, match_lines, summary_table, write_maps

    map_path = None if args.map is None else check_map_path(args.map)
    with StepProgress() as steps:
        report = reconstruct_set(
            data,
            settings,
            step_progress=steps,
            saturation=args.saturation,
            camera=camera,
        )
    for i, r in enumerate(report.results):
        for line in r.warnings:
            say(f"warning: sample {i}: {line}")
    if map_path is not None:
        say(f"wavefront map: {write_maps(report, map_path)}")
    if args.json:
        print(report.model_dump_json(exclude_none=True))
        return 0
    print(summary_table(report))
    for line in match_lines(report):
        print(line)
    print(coefficient_table(report))
    return 0


def _camera_noise(args: argparse.Namespace, kind):
    """--gain and --read-noise as the camera's noise, checked; None where not given."""
    if args.saturation is not None and not args.saturation > 0:
        raise InputError(f"--saturation must be > 0 ADU, got {args.saturation}")
    if args.gain is None:
        if args.read_noise is not None:
            raise InputError("--read-noise needs --gain (electrons per ADU)")
        return None
    if not args.gain > 0 or not (args.read_noise or 0.0) >= 0:
        raise InputError("--gain must be > 0 electrons per ADU and --read-noise >= 0 electrons")
    return kind(args.gain, args.read_noise or 0.0)


def _dataset_defaults():
    from calibration.settings import DatasetOptions

    return DatasetOptions()


def cmd_dataset_generate(args: argparse.Namespace, config: Config) -> int:
    from aoctl.core.optics.camera import CameraModel
    from calibration.dataset import save_npz
    from calibration.synthetic import SyntheticSpec, generate

    if not args.out.endswith(".npz"):
        raise InputError(f"{args.out}: the output file must end in .npz")
    d = _dataset_defaults()
    camera_flags = {
        "photons": args.photons,
        "read_noise": args.read_noise,
        "background": args.background,
        "bit_depth": args.bits,
        "peak_fraction": args.peak_fraction,
    }
    camera_set = {k: v for k, v in camera_flags.items() if v is not None}
    try:
        camera = CameraModel(**camera_set) if camera_set else None
        spec = SyntheticSpec(
            n_modes=args.modes,
            count=args.count,
            seed=args.seed,
            diversity=tuple(args.diversity) if args.diversity else d.diversity,
            pixel_scale=args.pixel_scale if args.pixel_scale is not None else d.pixel_scale,
            size=args.size if args.size is not None else d.size,
            pupil_pixels=args.pupil_pixels if args.pupil_pixels is not None else d.pupil_pixels,
            augment_strength=args.augment,
            camera=camera,
        )
    except ValidationError as e:
        raise InputError(describe_validation_error(e)) from None
    if camera is not None and args.augment is not None:
        raise InputError("--augment applies to amplitude data; it cannot be combined with a camera model")
    t0 = time.perf_counter()

    def generated(_step: str, i: int, n: int) -> None:
        if i == n or i % 64 == 0:
            say(f"generated {i}/{n}")

    data = generate(spec, step_progress=generated)
    path = save_npz(args.out, data)
    say(
        f"wrote {path}: {data.n_samples} samples x {len(spec.diversity)} planes of {spec.size}^2 "
        f"({data.kind}) in {time.perf_counter() - t0:.1f} s"
    )
    return 0


def cmd_demo(args: argparse.Namespace, config: Config) -> int:
    import numpy as np

    from aoctl.core.optics.metrics import efficiency, residual_rms, wavefront_rms
    from aoctl.core.optics.zernike import noll_to_nm
    from calibration.dataset import PhaseDiversitySet
    from calibration.protocol import sample_coefficients
    from calibration.reconstruct import reconstruct_set
    from calibration.synthetic import SyntheticSpec, render

    settings = _reconstruction_settings(args, config)
    if not 0 < args.scale <= 1:
        raise InputError(f"--scale must lie in (0, 1], got {args.scale}")
    d = _dataset_defaults()
    spec = SyntheticSpec(
        n_modes=settings.modes,
        count=1,
        seed=args.sample_seed,
        diversity=d.diversity,
        pixel_scale=d.pixel_scale,
        size=d.size,
        pupil_pixels=d.pupil_pixels,
    )
    truth = sample_coefficients(settings.modes, 1, np.random.default_rng(args.sample_seed), scale=args.scale)
    say(
        f"simulated bench: {settings.modes} Noll modes, planes at {list(spec.diversity)} waves of Z4, "
        f"{spec.size}x{spec.size} px at {spec.pixel_scale} lambda F/D, made at {spec.pupil_pixels} px "
        f"across the pupil; reconstructing with {settings.resolved_method()} ({settings.init} init, "
        f"{settings.starts} start(s))"
    )
    data = PhaseDiversitySet(
        images=render(spec, truth),
        diversity=np.asarray(spec.diversity),
        pixel_scale=spec.pixel_scale,
        kind="amplitude",
        coefficients=truth,
    )
    report = reconstruct_set(data, settings)
    result, truth = report.results[0], truth[0]
    found = np.asarray(result.coefficients)
    if args.json:
        print(json.dumps({"truth": truth.tolist(), **report.model_dump(exclude_none=True)}))
        return 0
    print(f"{'j':>3} {'(n, m)':>8} {'true':>9} {'found':>9} {'error':>9}")
    for j in range(4, settings.modes + 1):
        n, m = noll_to_nm(j)
        print(f"{j:>3} {f'({n}, {m})':>8} {truth[j - 1]:9.4f} {found[j - 1]:9.4f} {found[j - 1] - truth[j - 1]:9.1e}")
    print(
        f"input RMS {wavefront_rms(truth):.4f} waves; residual RMS {residual_rms(found, truth):.2e} waves; "
        f"efficiency {efficiency(found, truth):.4f}; {result.seconds:.2f} s "
        f"({result.evaluations} objective evaluations)"
    )
    return 0


# the device and compute commands: run inside the process settings ([process])
COMMANDS: dict[str, Callable[[argparse.Namespace, object], int]] = {
    "reconstruct": cmd_reconstruct,
    "dataset": cmd_dataset_generate,
    "demo": cmd_demo,
    "train": lambda args, config: train.cmd_train(args),
    "calibrate": calibrate.cmd_calibrate,
    "report": lambda args, config: calibrate.cmd_report(args),
    "serve": daemon.cmd_serve,
    "cameras": cameras.cmd_cameras,
    "check-bench": check_bench.cmd_check_bench,
    "grab": grab.cmd_grab,
}


def _run(args: argparse.Namespace, config, parser: argparse.ArgumentParser) -> int:
    """The device and compute commands, inside the process settings."""
    command = COMMANDS.get(args.command)
    if command is None:  # pragma: no cover - argparse knows the same commands
        parser.error(f"unknown command {args.command}")
    return command(args, config)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command in CLIENT_VERBS:
            from aoctl.daemon.settings import load_client_config

            return daemon.cmd_client(args, load_client_config(args.config))
        from aoctl.config import load_config

        config = load_config(args.config)
        if args.command == "keys":
            return daemon.cmd_keys(args)
        from aoctl.process import applied

        process = config.process
        if args.command == "train":  # the trainer sets its own threads ([training] threads)
            process = process.model_copy(update={"torch_threads": None})
        elif getattr(args, "threads", None) is not None:
            if not 1 <= args.threads <= 256:
                raise InputError(f"--threads must lie in 1..256, got {args.threads}")
            process = process.model_copy(update={"torch_threads": args.threads})
        with applied(process):
            return _run(args, config, parser)
    except AoctlError as e:
        print(f"aoctl: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt as e:
        print("aoctl: interrupted", file=sys.stderr)
        for note in getattr(e, "__notes__", ()):
            print(f"aoctl: {note}", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (| head): nothing more to say to it
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as e:  # noqa: BLE001 - one line for the user, traceback on request
        if args.debug:
            raise
        print(
            f"aoctl: internal error: {e.__class__.__name__}: {e} (rerun with --debug for the traceback)",
            file=sys.stderr,
        )
        return EXIT_INTERNAL
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
