"""Benchmark: frames through the real camera stacks aoctl drives, without hardware.

pylon's camera emulation (`PYLON_CAMEMU=1`) and Aravis's fake GigE Vision camera
(`arv-fake-gv-camera-0.8` on 127.0.0.1), each opened by its aoctl driver with a focal-camera ROI,
software triggered, as a calibration grabs: the time of one `grab()` (trigger to pixels in numpy)
and the frames per second, with the driver's dropped and incomplete counts.

    python bench/camera_stacks.py --frames 300 --roi 128
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[1] / "out" / "bench" / "camera_stacks.jsonl"


def measure(camera, frames: int) -> dict:
    with camera as cam:
        for _ in range(5):  # the stream started, the first buffers through
            cam.grab()
        times = []
        t0 = time.perf_counter()
        for _ in range(frames):
            t = time.perf_counter()
            cam.grab()
            times.append(time.perf_counter() - t)
        wall = time.perf_counter() - t0
        s = cam.status()
    ms = np.array(times) * 1e3
    return {"grab_ms_median": float(np.median(ms)), "grab_ms_p99": float(np.percentile(ms, 99)),
            "fps": frames / wall, "dropped": s.get("dropped"), "incomplete": s.get("incomplete"),
            "pixel_format": s.get("pixel_format")}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--roi", type=int, default=128, help="a square ROI this many pixels across")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    os.environ.setdefault("PYLON_CAMEMU", "1")
    from drivers.camera import CameraSettings, Roi

    settings = CameraSettings(exposure_s=0.001, roi=Roi(x=0, y=0, width=args.roi, height=args.roi))
    rows = []
    try:
        from drivers.pylon_camera import PylonCamera, PylonCameraOptions

        rows.append({"stack": "pylon emulation", **measure(PylonCamera(PylonCameraOptions(), settings), args.frames)})
    except Exception as e:  # noqa: BLE001 - a stack that is not here is said, the other measured
        print(f"pylon: {e}")
    if shutil.which("arv-fake-gv-camera-0.8"):
        from drivers.aravis_camera import AravisCamera, AravisCameraOptions

        fake = subprocess.Popen(["arv-fake-gv-camera-0.8", "-i", "127.0.0.1", "-s", "BENCH1"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        try:
            time.sleep(1.0)
            camera = AravisCamera(AravisCameraOptions(serial_number="BENCH1"), settings)
            rows.append({"stack": "Aravis, fake GigE Vision camera", **measure(camera, args.frames)})
        except Exception as e:  # noqa: BLE001
            print(f"aravis: {e}")
        finally:
            fake.kill()
            fake.wait()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("a") as f:
        f.writelines(json.dumps({**r, "roi": args.roi, "frames": args.frames}) + "\n" for r in rows)
    print("| stack | pixel format | grab median / p99 | frames/s | dropped, incomplete |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['stack']} | {r['pixel_format']} | {r['grab_ms_median']:.2f} / {r['grab_ms_p99']:.2f} ms | "
              f"{r['fps']:.0f} | {r['dropped']}, {r['incomplete']} |")  # fmt: skip


if __name__ == "__main__":
    main()
