"""Benchmark: frames through the real camera stacks aoctl drives, without hardware.

pylon's camera emulation (`PYLON_CAMEMU=1`) and Aravis's fake GigE Vision camera
(`arv-fake-gv-camera-0.8` on 127.0.0.1), each opened by its aoctl driver with a focal-camera ROI,
software triggered, as a calibration grabs: the time of one `grab()` (trigger to pixels in numpy),
the frames per second and the CPU per frame, against the stack's own trigger-retrieve-copy loop
on the same open camera (the driver's overhead as a ratio), with the driver's dropped and
incomplete counts.

    python bench/camera_stacks.py --frames 300 --roi 128 [--pixel-formats Mono8 Mono16] [--loop-steps 100]

Each pixel format a camera has is measured (the others are said and skipped).  `--loop-steps` adds
the loop's frame to command with the WFS camera on pylon's emulation (the simulated bench's frames
played through it); Aravis's fake camera cannot show the bench's spots, so it has no such row.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import threading
import time
from contextlib import contextmanager, nullcontext
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[1] / "out" / "bench" / "camera_stacks.jsonl"


def _loop(grab, frames: int) -> dict:
    """Time `frames` calls of grab(): wall ms each (median, p99), frames/s and CPU ms per frame."""
    for _ in range(5):  # the stream started, the first buffers through
        grab()
    times = []
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(frames):
        t = time.perf_counter()
        grab()
        times.append(time.perf_counter() - t)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ms = np.array(times) * 1e3
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "fps": frames / wall,
            "cpu_ms": 1e3 * cpu / frames}  # fmt: skip


def _pylon_raw(cam):
    """One frame by pylon's own calls on the driver's open camera: trigger, retrieve, copy, release."""
    from pypylon import pylon

    def grab():
        cam._cam.WaitForFrameTriggerReady(1000, 0)
        cam._cam.ExecuteSoftwareTrigger()
        result = cam._cam.RetrieveResult(2000, pylon.TimeoutHandling_ThrowException)
        np.array(result.GetArray(), copy=True)
        result.Release()

    return grab


def _aravis_raw(cam):
    """One frame by Aravis's own calls on the driver's open stream: trigger, pop, copy, push back."""

    def grab():
        cam._cam.software_trigger()
        buffer = cam._stream.timeout_pop_buffer(2_000_000)
        np.frombuffer(buffer.get_data(), np.uint8 if cam.bit_depth == 8 else np.uint16).copy()
        cam._stream.push_buffer(buffer)

    return grab


def _genicam_raw(cam):
    """One frame by harvesters' own calls on the driver's open camera: fetch, copy, queue back (the camera
    free runs: no trigger, and none of the driver's letting go of frames that began before the call)."""

    def grab():
        buffer = cam._ia.fetch(timeout=2.0)
        np.array(buffer.payload.components[0].data, copy=True)
        buffer.queue()

    return grab


@contextmanager
def loop_running():
    """The default simulated bench's loop stepping on a thread of its own (its WFS frames rendered by the
    simulator: more CPU than a camera's), for the cameras to be measured beside it; yields its step count."""
    from aoctl.config import Config
    from aoctl.devices import open_devices
    from aoctl.session import build_loop

    cfg = Config()
    with open_devices(cfg) as dev:
        loop = build_loop(dev, cfg)
        loop.measure_interaction_matrix()
        loop.converge()
        stop = threading.Event()
        steps = [0]

        def run():
            while not stop.is_set():
                loop.step()
                steps[0] += 1

        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        try:
            yield steps
        finally:
            stop.set()
            thread.join()


def measure(camera, frames: int, raw) -> dict:
    """The driver's grab() and, on the same open camera, the stack's own loop."""
    with camera as cam:
        driver = _loop(cam.grab, frames)
        cam.grab()  # the stream running for the raw loop
        own = _loop(raw(cam), frames)
        s = cam.status()
    return {"driver": driver, "own": own, "dropped": s.get("dropped"), "incomplete": s.get("incomplete"),
            "pixel_format": s.get("pixel_format")}  # fmt: skip


def frame_to_command(steps: int) -> dict:
    """The loop on the default simulated bench with its WFS camera played through pylon's emulation
    (sim/playback.py, Mono12 at the WFS's 1024 px): per step, the grab through the stack (trigger to
    numpy), the loop's delivery-to-command latency, and their sum; the playback itself (writing the
    image, restarting the stream) comes before the exposure and is left out."""
    from aoctl.config import Config
    from aoctl.devices import open_devices
    from aoctl.session import build_loop
    from drivers.pylon_camera import PylonCamera, PylonCameraOptions
    from sim.playback import PlayedCamera

    cfg = Config()
    with open_devices(cfg) as dev:
        wfs = PlayedCamera(dev.wfs_camera, PylonCamera(PylonCameraOptions(pixel_format="Mono12")))
        grabs = []
        own = wfs.stack.grab

        def timed(timeout_s: float = 2.0):
            t = time.perf_counter()
            frame = own(timeout_s)
            grabs.append(time.perf_counter() - t)
            return frame

        wfs.stack.grab = timed
        with wfs:
            dev.wfs_camera = wfs
            loop = build_loop(dev, cfg)
            loop.measure_interaction_matrix()
            loop.converge()
            grabs.clear()
            latency = []
            for _ in range(steps):
                loop.step()
                latency.append(loop.stats.latency_s)
            residual = loop.stats.residual_rms_px
    g, lat = np.array(grabs[-steps:]) * 1e3, np.array(latency) * 1e3
    total = g + lat
    return {"stack": "pylon emulation (playback)", "pixel_format": "Mono12", "steps": steps,
            "grab_ms": float(np.median(g)), "latency_ms": float(np.median(lat)), "total_ms": float(np.median(total)),
            "total_p99_ms": float(np.percentile(total, 99)), "residual_rms_px": residual}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--roi", type=int, default=128, help="a square ROI this many pixels across")
    parser.add_argument("--pixel-formats", nargs="+", default=["Mono8", "Mono10", "Mono12", "Mono16"],
                        help="each one the camera has is measured")  # fmt: skip
    parser.add_argument("--loop-steps", type=int, default=0, help="also the loop's frame to command (WFS via pylon)")
    parser.add_argument("--with-loop", action="store_true", help="the cameras measured with the loop running")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    with loop_running() if args.with_loop else nullcontext([0]) as loop_steps:
        t0 = time.perf_counter()
        rows = stacks(args)
        loop_rate = loop_steps[0] / (time.perf_counter() - t0)
    if args.with_loop:
        print(f"the loop ran beside them at {loop_rate:.0f} steps/s")
    print("| stack | ROI | driver: grab median / p99, frames/s, CPU per frame | the stack's own loop | "
          "driver / own (median) | dropped, incomplete |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for r in rows:
        d, o = r["driver"], r["own"]
        print(f"| {r['stack']} ({r['pixel_format']}) | {args.roi} px | {d['median']:.2f} / {d['p99']:.2f} ms, "
              f"{d['fps']:.0f}/s, {d['cpu_ms']:.2f} ms | {o['median']:.2f} / {o['p99']:.2f} ms, {o['fps']:.0f}/s, "
              f"{o['cpu_ms']:.2f} ms | {d['median'] / o['median']:.2f} | "
              f"{r['dropped']}, {r['incomplete']} |")  # fmt: skip
    if args.loop_steps:
        r = frame_to_command(args.loop_steps)
        with args.out.open("a") as f:
            f.write(json.dumps(r) + "\n")
        print(
            f"\nloop, WFS through {r['stack']} ({r['pixel_format']}, 1024 px), {r['steps']} steps: grab "
            f"{r['grab_ms']:.1f} ms + delivery to command {r['latency_ms']:.1f} ms = {r['total_ms']:.1f} ms "
            f"(p99 {r['total_p99_ms']:.1f}); residual {r['residual_rms_px']:.3f} px"
        )


def stacks(args) -> list[dict]:
    """Each stack here, in each of `args.pixel_formats` its camera has; the rows, also appended to args.out."""
    os.environ.setdefault("PYLON_CAMEMU", "1")
    from drivers.camera import CameraSettings, Roi
    from drivers.errors import OutOfRange

    settings = CameraSettings(exposure_s=0.001, roi=Roi(x=0, y=0, width=args.roi, height=args.roi))
    rows = []
    for fmt in args.pixel_formats:
        try:
            from drivers.pylon_camera import PylonCamera, PylonCameraOptions

            camera = PylonCamera(PylonCameraOptions(pixel_format=fmt), settings)
            rows.append({"stack": "pylon emulation", **measure(camera, args.frames, _pylon_raw)})
        except OutOfRange as e:
            print(f"pylon: {e}")
        except Exception as e:  # noqa: BLE001 - a stack that is not here is said, the other measured
            print(f"pylon: {e}")
            break
    if shutil.which("arv-fake-gv-camera-0.8"):
        from drivers.aravis_camera import AravisCamera, AravisCameraOptions

        fake = subprocess.Popen(["arv-fake-gv-camera-0.8", "-i", "127.0.0.1", "-s", "BENCH1"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        try:
            time.sleep(1.0)
            for fmt in args.pixel_formats:
                camera = AravisCamera(AravisCameraOptions(serial_number="BENCH1", pixel_format=fmt), settings)
                try:
                    rows.append({"stack": "Aravis, fake GigE Vision camera", **measure(camera, args.frames,
                                                                                         _aravis_raw)})  # fmt: skip
                except OutOfRange as e:
                    print(f"aravis: {e}")
        except Exception as e:  # noqa: BLE001
            print(f"aravis: {e}")
        finally:
            fake.kill()
            fake.wait()
    try:
        import genicam

        from drivers.genicam_camera import GenICamCamera, GenICamCameraOptions

        viky = str(Path(genicam.__file__).parent / "viky.cti")  # the producer genicam ships: Mono8 only
        camera = GenICamCamera(GenICamCameraOptions(producer=viky, serial_number="0", exposure_node="",
                                                    gain_node=""), settings)  # fmt: skip
        rows.append({"stack": "GenTL, genicam's simulated producer", **measure(camera, args.frames, _genicam_raw)})
    except Exception as e:  # noqa: BLE001
        print(f"genicam: {e}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("a") as f:
        f.writelines(json.dumps({**r, "roi": args.roi, "frames": args.frames, "with_loop": args.with_loop}) + "\n"
                     for r in rows)  # fmt: skip
    return rows


if __name__ == "__main__":
    main()
