"""`aoctl calibrate`: NCPA calibration of the WFS reference on the configured devices."""

from __future__ import annotations

import argparse
import time

from aoctl.core.errors import InputError

from .calibration_output import print_result, show_iteration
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


def add_report_parser(sub) -> None:
    p = sub.add_parser(
        "report",
        help="write a calibration run's report again (report.html and the PNG plots) from its directory",
        description="Reads RUN_DIR/result.json, config.json and frames/ and writes report.html (self-contained) "
        "and the PNG plots beside them, as the run did at its end.",
    )
    add_config_flag(p)
    p.add_argument("run_dir", metavar="RUN_DIR", help="a calibration run directory (under run_root)")


def cmd_report(args: argparse.Namespace) -> int:
    from aoctl.control.report import write_report

    say(f"reading {args.run_dir}")
    paths = write_report(args.run_dir)
    for path in paths:
        print(path)
    return 0


def _settings(args: argparse.Namespace, config):
    keys = ("iterations", "modes", "gain", "method", "stop_when_converged", "run_root")
    return with_flags(config.calibration, args, keys)


def cmd_calibrate(args: argparse.Namespace, config) -> int:
    from aoctl.core.progress import StepProgress
    from aoctl.devices import open_devices
    from aoctl.session import build_loop, build_reconstructor, calibration_config, focal_model_shape, run_calibration

    settings = _settings(args, config)
    if args.daemon:
        from .daemon import calibrate_via_daemon, with_endpoints

        if args.method is not None or args.stop_when_converged or args.run_root is not None:
            raise InputError("--daemon takes --iterations, --modes and --gain; the rest is the daemon's config")
        return calibrate_via_daemon(args, with_endpoints(config, args), settings)
    config = calibration_config(config.model_copy(update={"calibration": settings}))
    t0 = time.perf_counter()
    say(
        f"opening the devices: mirror {config.mirror.driver}, WFS {config.wfs_camera.driver}, "
        f"focal {config.focal_camera.driver}"
    )
    with StepProgress() as steps, open_devices(config) as devices:
        loop = build_loop(devices, config)
        reconstruct = build_reconstructor(config, focal_model_shape(devices, config))
        say(f"devices open ({time.perf_counter() - t0:.1f} s); {loop.wfs.sub.count} subapertures")
        n = devices.mirror.n_electrodes
        modes = f", then {n} mirror modes" if config.loop.modal_pokes else ""
        label = f"interaction matrix: {n} electrodes{modes}, push-pull twice"
        loop.measure_interaction_matrix(step_progress=steps.under(label))
        say("closing the loop")
        loop.converge()
        c = loop.control
        noisy = f", {c.dropped_for_noise} more dropped as within the matrix's noise" if c.dropped_for_noise else ""
        say(f"loop closed: {c.modes_kept} modes kept{noisy}, slope error {loop.stats.residual_rms_px:.3f} px")
        note = loop.noise_note()
        if note:
            say(f"warning: {note}")
        result, plots = run_calibration(
            devices, loop, config, reconstruct, progress=show_iteration, step_progress=steps
        )
    print_result(result, plots, args.json, time.perf_counter() - t0)
    return 0
