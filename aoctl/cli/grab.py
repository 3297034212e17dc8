"""`aoctl grab`: frames from one camera of an installed stack, to look at before trusting it.

Writes DIR/frame_NNNN.tiff (the camera's own bit depth, no rescaling: valid input for `aoctl
reconstruct`) and DIR/frames.jsonl (one JSON object per frame: frame_id, timestamp_s on the
camera's clock, exposure_us, gain, pixel_format, roi as [x, y, w, h], dropped_before).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from aoctl.core.errors import InputError

from .common import add_config_flag, say

STACKS = ("pylon", "aravis")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "grab",
        help="grab frames from one camera (pylon or Aravis) into TIFF files and a JSON-lines record",
        description="Opens the camera by serial number or user-defined name through its stack's aoctl driver (as "
        "[*_camera] driver = 'pylon' or 'aravis' would), grabs --count frames and writes each as a TIFF at the "
        "camera's own bit depth with one JSON line of what the camera reported. `aoctl cameras` lists the serials.",
    )
    add_config_flag(p)
    p.add_argument("--camera", required=True, metavar="ID", help="serial number or user-defined name")
    p.add_argument("--stack", choices=STACKS, help="default: the stack that sees the camera")
    p.add_argument("--count", type=int, default=10, help="frames to grab (default 10)")
    p.add_argument("--exposure-us", type=float, default=1000.0, help="exposure, us (default 1000)")
    p.add_argument("--gain", type=float, default=1.0, help="linear gain, 1 = the camera's 0 dB (default 1)")
    p.add_argument("--roi", metavar="X,Y,W,H", help="the camera's own ROI, pixels (default: the whole sensor)")
    p.add_argument("--pixel-format", help="Mono8, Mono10, Mono12, Mono16, ... (default: the deepest mono one)")
    p.add_argument("--trigger", choices=["software", "hardware"], default="software")
    p.add_argument("-o", "--out", required=True, type=Path, metavar="DIR", help="a new or empty directory")


def _roi(text: str | None) -> dict | None:
    if text is None:
        return None
    try:
        x, y, w, h = (int(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"--roi {text!r}: give X,Y,W,H as four whole numbers of pixels") from None
    return {"x": x, "y": y, "width": w, "height": h}


def _stack_of(camera: str) -> str:
    """The installed stack that sees a camera of this serial or id."""
    from .cameras import find

    found, _ = find([])
    for c in found:
        if camera in (c["serial"], c["user_id"]) and c["stack"] in STACKS:
            return c["stack"]
    raise InputError(f"no installed camera stack sees a camera {camera!r} (aoctl cameras lists what they see)")


def _open(args: argparse.Namespace):
    from drivers.camera import CameraSettings
    from drivers.registry import make_camera

    stack = args.stack or _stack_of(args.camera)
    options = {"serial_number": args.camera}
    if args.pixel_format:
        options["pixel_format"] = args.pixel_format
    camera = make_camera(stack, options)
    try:  # the settings are checked before the camera is opened, the ROI against its sensor after
        settings = CameraSettings(exposure_s=args.exposure_us * 1e-6, gain=args.gain, trigger=args.trigger)
    except ValueError as e:
        raise InputError(f"camera settings: {str(e).splitlines()[-1]}") from None
    camera.configure(**settings.model_dump())
    return stack, camera


def cmd_grab(args: argparse.Namespace, config) -> int:
    import cv2

    from aoctl.core.progress import StepProgress

    if args.count < 1:
        raise InputError("--count must be at least 1")
    out: Path = args.out
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"{out}: not an empty directory (grab writes frame_NNNN.tiff and frames.jsonl there)")
    roi = _roi(args.roi)
    stack, camera = _open(args)
    out.mkdir(parents=True, exist_ok=True)
    with camera, (out / "frames.jsonl").open("w") as record, StepProgress() as steps:
        if roi is not None:
            camera.configure(roi=roi)
        settings = camera.settings
        box = [0, 0, camera.frame_shape[1], camera.frame_shape[0]] if settings.roi is None else [
            settings.roi.x, settings.roi.y, settings.roi.width, settings.roi.height]  # fmt: skip
        dropped = camera.status().get("dropped") or 0
        for k in range(args.count):
            steps(f"grabbing from {stack} camera {args.camera}", k, args.count)
            frame = camera.grab()
            path = out / f"frame_{k:04d}.tiff"
            if not cv2.imwrite(str(path), frame.pixels, [cv2.IMWRITE_TIFF_COMPRESSION, 1]):  # 1: uncompressed
                raise InputError(f"{path}: could not be written")
            now = camera.status().get("dropped") or 0
            record.write(json.dumps({
                "file": path.name, "frame_id": frame.device_frame_number, "timestamp_s": frame.device_timestamp,
                "exposure_us": frame.exposure_s * 1e6, "gain": frame.gain,
                "pixel_format": camera.status().get("pixel_format"), "bit_depth": frame.bit_depth, "roi": box,
                "dropped_before": now - dropped,
            }) + "\n")  # fmt: skip
            dropped = now
        steps(f"grabbing from {stack} camera {args.camera}", args.count, args.count)
        incomplete = camera.status().get("incomplete")
    say(f"wrote {args.count} frames to {out} (frames.jsonl: what the camera reported; incomplete frames: {incomplete})")
    return 0
