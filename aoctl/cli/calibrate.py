"""`aoctl calibrate`: NCPA calibration of the WFS reference on the configured devices."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from aoctl.errors import InputError

from .common import add_config_flag, say, with_flags


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="calibrate the WFS reference so the focus is diffraction limited (hybrid phase diversity)",
        description="Closes the loop, makes the phase diversity with the mirror, reconstructs with the hybrid "
        "method and moves the reference, ITERATIONS times; writes a run directory with frames, numbers and plots.",
    )
    add_config_flag(p)
    p.add_argument("--iterations", type=int, help="correction iterations (default from config, 9)")
    p.add_argument("--modes", type=int, help="Noll modes corrected (default 25)")
    p.add_argument("--gain", type=float, help="reference update gain (default 1.0)")
    p.add_argument("--method", choices=["hybrid", "lbfgs"], help="reconstruction of each iteration")
    p.add_argument("--stop-when-converged", action="store_true", default=None)
    p.add_argument("--run-root", help="where run directories are made (default runs/calibration)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON document on stdout")
    p.add_argument(
        "--daemon",
        action="store_true",
        help="run it as a job of the running daemon (aoctl serve) instead of in this process",
    )
    p.add_argument("--command-endpoint", help="with --daemon: the daemon's command socket (default from [daemon])")


def _settings(args: argparse.Namespace, config):
    keys = ("iterations", "modes", "gain", "method", "stop_when_converged", "run_root")
    return with_flags(config.calibration, args, keys)


def cmd_calibrate(args: argparse.Namespace, config) -> int:
    from aoctl.devices import open_devices
    from aoctl.lock import DeviceLock
    from aoctl.session import build_loop, build_reconstructor, calibration_config, focal_model_shape, run_calibration

    settings = _settings(args, config)
    if args.daemon:
        from .daemon import calibrate_via_daemon, with_endpoints

        if args.method is not None or args.stop_when_converged or args.run_root is not None:
            raise InputError("--daemon takes --iterations, --modes and --gain; the rest is the daemon's config")
        return calibrate_via_daemon(args, with_endpoints(config, args), settings)
    config = calibration_config(config.model_copy(update={"calibration": settings}))
    t0 = time.perf_counter()
    with DeviceLock(config.process.device_lock_file), open_devices(config) as devices:
        loop = build_loop(devices, config)
        reconstruct = build_reconstructor(config, focal_model_shape(devices, config))
        say(
            f"devices: mirror {config.mirror.driver}, WFS {config.wfs_camera.driver}, "
            f"focal {config.focal_camera.driver}; {loop.wfs.sub.count} subapertures"
        )
        say(f"measuring the interaction matrix ({devices.mirror.n_electrodes} electrodes, push-pull)")
        loop.measure_interaction_matrix()
        loop.converge()
        c = loop.control
        noisy = f", {c.dropped_for_noise} more dropped as within the matrix's noise" if c.dropped_for_noise else ""
        say(f"loop closed: {c.modes_kept} modes kept{noisy}, slope error {loop.stats.residual_rms_px:.3f} px")
        note = loop.noise_note()
        if note:
            say(f"warning: {note}")
        say(f"{'iter':>4} {'Strehl':>7} {'true':>7} {'residual':>9} {'s':>6}")
        result, plots = run_calibration(devices, loop, config, reconstruct, progress=show_iteration)
    print_result(result, plots, args.json, time.perf_counter() - t0)
    return 0


def show_iteration(item) -> None:
    """One live progress line: iteration, estimated and true Strehl, residual (waves), seconds."""
    true = f"{item.true_strehl:7.3f}" if item.true_strehl is not None else "      -"
    say(f"{item.iteration:>4} {item.strehl:7.3f} {true} {item.residual_rms:9.4f} {item.seconds:6.1f}")


def print_result(result, plots, as_json: bool, seconds: float) -> None:
    """The final summary (stderr) and, with --json, the result document (stdout)."""
    if as_json:
        print(json.dumps(result.model_dump(exclude_none=True)))
    say(
        f"best reference from iteration {result.best_iteration}; Strehl {result.initial_strehl:.3f} -> "
        f"{max([result.initial_strehl] + [r.strehl for r in result.iterations]):.3f}"
        + (
            f" (mirror fitting limit {result.fitting_limit_strehl:.3f})"
            if result.truth_available
            else " (true Strehl and fitting limit: not available, these drivers offer no truth)"
        )
        + f"; {seconds:.0f} s"
    )
    if result.registration is not None:
        say(result.registration.summary())
    for line in result.warnings:
        say(f"warning: {line}")
    names = ", ".join(Path(p).name for p in plots)
    say(f"report: {result.run_dir} ({names}, result.json, iterations.jsonl, frames/)")
