"""`aoctl check-bench`: the mirror and both cameras checked together before a calibration trusts them."""

from __future__ import annotations

import argparse
import time

from .common import add_config_flag, say


def add_parser(sub) -> None:
    p = sub.add_parser(
        "check-bench",
        help="check the configured mirror and cameras together: seen, stroke, settling, exposure",
        description="Opens the devices of the config, measures the interaction matrix, closes the loop, then checks "
        "that the mirror moves what each camera sees, how much tip/tilt and defocus the mirror makes within its "
        "limits (against what registration and the diversity need), that a frame grabbed right after a write "
        "shows it, and that each camera's signal follows its exposure (aoctl/control/bench_checks.py). Exits 0 "
        "when every check passes, 1 when one fails.",
    )
    add_config_flag(p)
    p.add_argument("--json", action="store_true", help="the report as one JSON document on stdout")


def cmd_check_bench(args: argparse.Namespace, config) -> int:
    from aoctl.control.bench_checks import check_bench
    from aoctl.devices import open_devices
    from aoctl.session import build_loop, calibration_config

    config = calibration_config(config)
    t0 = time.perf_counter()
    say(f"opening the devices: mirror {config.mirror.driver}, WFS {config.wfs_camera.driver}, "
        f"focal {config.focal_camera.driver}")  # fmt: skip
    with open_devices(config) as devices:
        loop = build_loop(devices, config)
        say("measuring the interaction matrix")
        loop.measure_interaction_matrix()
        loop.converge()
        say("checking the bench")
        report = check_bench(loop, devices.focal_camera, config.calibration)
    if args.json:
        print(report.model_dump_json())
    else:
        width = max(len(c.name) for c in report.checks)
        for c in report.checks:
            print(f"{'ok  ' if c.passed else 'FAIL'}  {c.name.ljust(width)}  {c.says}")
        print(f"{'every check passed' if report.passed else 'a check failed'} ({time.perf_counter() - t0:.0f} s)")
    return 0 if report.passed else 1
