"""Daemon benchmark: status round trip on loopback while the loop runs, and the cost of telemetry.

Starts `aoctl serve` on the default simulated bench (paper geometry, ~1100 subapertures)
with tcp://127.0.0.1 endpoints, measures the interaction matrix, closes the loop, then:

1. status round trips from a REQ socket, `--requests` of them, p50/p99/max;
2. the loop rate with telemetry at 1 Hz against 100 Hz (a subscriber connected and
   reading), each over `--window` seconds, on a fresh daemon each, alternating;
3. what one loop message costs the publishing thread (the loop's share at 100 Hz).

    python bench/daemon_latency.py [--requests 3000] [--window 15] [--repeats 3] [--coarse]
                                   [--out out/bench/daemon.jsonl]

The simulated cameras render their frames on the daemon's CPU (on the lab PC the sensor
does that), so on a 2-core machine the loop, the renderer and the client share the cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zmq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aoctl.config import load_config  # noqa: E402
from aoctl.daemon.client import DaemonClient, DaemonUnavailable, subscribe  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


COARSE = "[wfs]\npitch_um = 272.0\n[sim.wfs]\nphotons = 1.2e6\nsamples_per_lenslet = 16\n"


def start(folder: Path, rate_hz: float, coarse: bool = False, extra: str = "") -> tuple[subprocess.Popen, Path]:
    """`aoctl serve` on the default bench (or the coarse one), loop closed; `extra` is appended to its config."""
    cfg = folder / f"config-{rate_hz:g}.toml"
    cfg.write_text(
        (COARSE if coarse else "")
        + f'[process]\ndevice_lock_file = "{folder}/lock"\n[calibration]\nrun_root = "{folder}/runs"\n'
        f'[daemon]\ncommand_endpoint = "tcp://127.0.0.1:{free_port()}"\n'
        f'telemetry_endpoint = "tcp://127.0.0.1:{free_port()}"\nstate_dir = "{folder}/state-{rate_hz:g}"\n'
        f'frame_endpoint = "tcp://127.0.0.1:{free_port()}"\n'
        f"telemetry_rate_hz = {rate_hz}\n" + extra
    )
    log = (folder / "serve.log").open("ab")
    p = subprocess.Popen([sys.executable, "-m", "aoctl", "serve", "--config", str(cfg)], stdout=log, stderr=log)
    config = load_config(cfg)
    deadline = time.monotonic() + 300
    while True:
        try:
            with DaemonClient(config.daemon, timeout_s=0.5) as c:
                c.request("status")
                break
        except DaemonUnavailable:
            if p.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError((folder / "serve.log").read_text()[-2000:]) from None
    with DaemonClient(config.daemon, timeout_s=600) as c:
        job = c.request("interaction.measure")
        assert c.wait_job(job["job"])["state"] == "done"
        c.request("loop.start")
    time.sleep(2.0)
    return p, cfg


def stop(p: subprocess.Popen) -> None:
    p.send_signal(signal.SIGTERM)
    p.wait(120)


def status_round_trips(endpoint: str, n: int) -> np.ndarray:
    s = zmq.Context.instance().socket(zmq.REQ)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(endpoint)
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        s.send(b'{"id":"b","cmd":"status"}')
        reply = s.recv()
        out[i] = time.perf_counter() - t0
        assert b'"ok": true' in reply
    s.close()
    return out


def loop_rate(config, window_s: float, subscribe_telemetry: bool) -> dict:
    received = [0]
    stop_flag = threading.Event()

    def listen() -> None:
        for _ in subscribe(config.daemon, ["loop"], timeout_s=5.0):
            received[0] += 1
            if stop_flag.is_set():
                return

    listener = threading.Thread(target=listen, daemon=True)
    if subscribe_telemetry:
        listener.start()
        time.sleep(0.5)
    with DaemonClient(config.daemon) as c:
        a = c.request("status")["loop"]["steps"]
        t0 = time.monotonic()
        time.sleep(window_s)
        b = c.request("status")["loop"]["steps"]
        t1 = time.monotonic()
        dropped = c.request("status")["telemetry"]["dropped"]
    stop_flag.set()
    return {"loop_hz": (b - a) / (t1 - t0), "telemetry_messages_per_s": received[0] / (t1 - t0), "dropped": dropped}


def publish_cost(n: int = 20000) -> dict:
    """Seconds the caller spends per telemetry.publish() of a loop message, with a subscriber reading."""
    from aoctl.daemon.telemetry import Telemetry

    context = zmq.Context.instance()
    t = Telemetry(context, "inproc://bench-telemetry")
    sub = context.socket(zmq.SUB)
    sub.connect("inproc://bench-telemetry")
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    time.sleep(0.2)
    got = [0]

    def drain() -> None:
        while sub.poll(1000):
            sub.recv_multipart()
            got[0] += 1

    reader = threading.Thread(target=drain)
    reader.start()
    payload = {
        "running": True,
        "steps": 1,
        "residual_rms_px": 0.03,
        "residual_rms_waves": 0.004,
        "rate_hz": 50.0,
        "latency_ms": 2.0,
        "saturations": 0,
        "valid_subapertures": 1092,
        "gain": 0.5,
        "leak": 0.0,
    }
    t0 = time.perf_counter()
    for k in range(n):
        t.publish("loop", {**payload, "steps": k})
    per_call = (time.perf_counter() - t0) / n
    reader.join()
    t.close()
    sub.close()
    return {
        "test": "publish_cost",
        "messages": n,
        "per_call_us": per_call * 1e6,
        "delivered": got[0],
        "loop_share_at_100hz": per_call * 100,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=3000)
    ap.add_argument("--window", type=float, default=15.0)
    ap.add_argument("--coarse", action="store_true", help="272 um lenslets (~280 subapertures): a faster loop")
    ap.add_argument("--repeats", type=int, default=3, help="alternating runs per telemetry rate")
    ap.add_argument("--out", default=str(ROOT / "out" / "bench" / "daemon.jsonl"))
    args = ap.parse_args()
    machine = {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "python": sys.version.split()[0],
    }
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        rows = []
        p, cfg = start(folder, 10.0, args.coarse)
        try:
            config = load_config(cfg)
            rtt = status_round_trips(config.daemon.command_endpoint, args.requests) * 1e3
            with DaemonClient(config.daemon) as c:
                loop = c.request("status")["loop"]
            rows.append(
                {
                    "test": "status_round_trip_ms",
                    "bench": "coarse" if args.coarse else "paper",
                    "requests": args.requests,
                    "p50": float(np.percentile(rtt, 50)),
                    "p99": float(np.percentile(rtt, 99)),
                    "max": float(rtt.max()),
                    "loop_hz_during": loop["rate_hz"],
                    "subapertures": loop["valid_subapertures"],
                }
            )
            print(json.dumps(rows[-1]), flush=True)
        finally:
            stop(p)
        rates: dict[float, list[float]] = {1.0: [], 100.0: []}
        for _ in range(args.repeats):  # alternating, so slow drifts of the machine hit both alike
            for rate in rates:
                p, cfg = start(folder, rate, args.coarse)
                try:
                    r = loop_rate(load_config(cfg), args.window, subscribe_telemetry=True)
                finally:
                    stop(p)
                rates[rate].append(r["loop_hz"])
                rows.append(
                    {"test": "loop_rate_with_telemetry", "telemetry_rate_hz": rate, "window_s": args.window, **r}
                )
                print(json.dumps(rows[-1]), flush=True)
        rows.append(publish_cost())
        print(json.dumps(rows[-1]), flush=True)
        base, fast = np.mean(rates[1.0]), np.mean(rates[100.0])
        rows.append(
            {
                "test": "telemetry_slowdown",
                "repeats": args.repeats,
                "loop_hz_1": base,
                "loop_hz_100": fast,
                "fraction": 1 - fast / base,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "a") as f:
        for r in rows:
            f.write(json.dumps({**r, "machine": machine, "time": time.time()}) + "\n")
    return 0


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):  # as aoctl's entry points do; threads set in main
        sys.exit(main())
