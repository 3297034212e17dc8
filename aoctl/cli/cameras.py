"""`aoctl cameras`: every camera each installed camera stack sees, and how to install the missing ones."""

from __future__ import annotations

import argparse
import importlib.util
import json

from .common import add_config_flag

# stack -> (the module it needs, how to install it)
STACKS = {
    "pylon": ("pypylon", "pip install 'aoctl[pylon]'"),
    "aravis": (
        "aravis",
        "pip install 'aoctl[aravis]' (on Debian first: apt install libgirepository1.0-dev libcairo2-dev pkg-config)",
    ),
    "genicam": ("harvesters", "pip install 'aoctl[genicam]' (and the camera vendor's GenTL producer, .cti)"),
}
COLUMNS = ("stack", "vendor", "model", "serial", "user_id", "interface")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "cameras",
        help="list the cameras every installed camera stack sees (serial numbers for [*_camera] options)",
        description="Asks each camera stack aoctl has a driver for: pylon (Basler), Aravis (GigE Vision and USB3 "
        "Vision), and GenICam through harvesters "
        "with the GenTL producers given by --cti. A stack that is not installed is named with the command that "
        "installs it.",
    )
    add_config_flag(p)
    p.add_argument("--cti", action="append", default=[], metavar="FILE", help="a GenTL producer for the genicam stack")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")


def find(producers: list[str]) -> tuple[list[dict[str, str]], list[dict[str, str]]]:
    """(cameras found, stacks missing or not asked, each with what to do)."""
    cameras, missing = [], []
    for stack, (module, install) in STACKS.items():
        if importlib.util.find_spec(module) is None:
            missing.append({"stack": stack, "why": f"{module} is not installed", "install": install})
        elif stack == "pylon":
            from drivers.pylon_camera import list_cameras

            cameras += list_cameras()
        elif stack == "aravis":
            from drivers.aravis_camera import list_cameras as aravis_cameras

            cameras += aravis_cameras()
        elif not producers:
            missing.append({"stack": stack, "why": "no GenTL producer given", "install": "aoctl cameras --cti FILE"})
        else:
            from drivers.genicam_camera import list_cameras as genicam_cameras

            cameras += genicam_cameras(producers)
    return cameras, missing


def cmd_cameras(args: argparse.Namespace, config) -> int:
    cameras, missing = find(args.cti)
    if args.json:
        print(json.dumps({"cameras": cameras, "missing": missing}))
        return 0
    if cameras:
        widths = [max(len(c), *(len(str(cam[c])) for cam in cameras)) for c in COLUMNS]
        print("  ".join(c.ljust(w) for c, w in zip(COLUMNS, widths, strict=True)))
        for cam in cameras:
            print("  ".join(str(cam[c]).ljust(w) for c, w in zip(COLUMNS, widths, strict=True)))
    else:
        print("no camera found")
    for m in missing:
        print(f"{m['stack']}: {m['why']}: {m['install']}")
    return 0
