"""Control-system bridges: how late a change reaches a subscribed client, what a read costs, what the
bridge costs the machine, beside the daemon's own status round trip in the same run.

`aoctl serve` on the fast simulated bench of tests/daemon_rig.py (a process), the loop closed;
each bridge as a process of its own on loopback:
  epics  `aoctl bridge epics`, read and monitored with caproto's threading client;
  tango  `aoctl bridge tango --nodb --port P --allow-writes`, with a pytango DeviceProxy.
For each: `--toggles` times loop.stop / loop.start sent to the daemon directly, and the time
until the bridge's client sees LOOP:RUNNING / LoopRunning change (event latency); `--reads`
reads of LOOP:RMS_PX / LoopResidualWaves (read latency); the bridge's CPU over `--window` s
with the loop running and nothing asked of it; the daemon's status round trip (`--reads`).

    python bench/bridge_latency.py [--toggles 40] [--reads 500] [--window 30] [--bridges epics tango]
Results: out/bench/bridge_latency.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aoctl.config import load_config  # noqa: E402
from aoctl.daemon.client import DaemonClient  # noqa: E402
from tests.daemon_rig import (  # noqa: E402
    channel_access_env,
    free_udp_tcp_port,
    start_process,
    wait_ready,
    write_config,
)


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def read_latency(read, n: int) -> list[float]:
    """Seconds each of `n` calls of read() took."""
    out = []
    for _ in range(n):
        t = time.perf_counter()
        read()
        out.append(time.perf_counter() - t)
    return out


def cpu_share(pid: int, window_s: float) -> float:
    """The share of a core process `pid` used over the next `window_s`."""
    c0, t0 = cpu_s(pid), time.monotonic()
    time.sleep(window_s)
    return (cpu_s(pid) - c0) / (time.monotonic() - t0)


def percentiles(seconds: list[float]) -> dict:
    ms = np.asarray(seconds) * 1e3
    return {"n": len(ms), "median_ms": round(float(np.median(ms)), 2), "p99_ms": round(float(np.percentile(ms, 99)), 2),
            "max_ms": round(float(ms.max()), 2)}  # fmt: skip


def toggle_latency(daemon: DaemonClient, seen: threading.Event, last: list, toggles: int) -> list[float]:
    """loop.stop/loop.start to the daemon; the time until the bridge's subscriber saw the new value."""
    out = []
    for k in range(toggles):
        running = k % 2 == 1
        seen.clear()
        t = time.perf_counter()
        daemon.request("loop.start" if running else "loop.stop")
        while not (seen.wait(10.0) and last[0] == running):
            seen.clear()
            if time.perf_counter() - t > 10.0:
                raise RuntimeError("no event within 10 s")
        out.append(time.perf_counter() - t)
        time.sleep(0.3)
    return out


def bench_epics(cfg: Path, daemon: DaemonClient, args) -> dict:
    from caproto.threading.client import Context

    env = channel_access_env(free_udp_tcp_port())
    os.environ.update(env)
    log = (cfg.parent / "epics.log").open("ab")
    p = subprocess.Popen([sys.executable, "-m", "aoctl", "bridge", "epics", "--config", str(cfg), "--prefix", "B:"],
                         stdout=log, stderr=log, env={**os.environ, **env})  # fmt: skip
    ctx = Context()
    try:
        running, rms = ctx.get_pvs("B:LOOP:RUNNING", "B:LOOP:RMS_PX", timeout=10.0)
        deadline = time.monotonic() + 60
        while True:
            try:
                running.wait_for_connection(timeout=2.0)
                rms.wait_for_connection(timeout=2.0)
                break
            except TimeoutError:
                assert time.monotonic() < deadline, "the IOC did not come up"
        seen, last = threading.Event(), [None]

        def on_running(sub, response) -> None:
            last[0] = bool(response.data[0])
            seen.set()

        sub = running.subscribe(data_type="time")
        sub.add_callback(on_running)
        time.sleep(2.0)
        events = toggle_latency(daemon, seen, last, args.toggles)
        daemon.request("loop.start")
        reads = read_latency(lambda: rms.read(timeout=5.0), args.reads)
        sub.clear()
        cpu = cpu_share(p.pid, args.window)
    finally:
        ctx.disconnect()
        p.send_signal(signal.SIGINT)
        p.wait(30)
    return {"event": percentiles(events), "read": percentiles(reads), "cpu_fraction_of_a_core": round(cpu, 4)}


def bench_tango(cfg: Path, daemon: DaemonClient, args) -> dict:
    import tango

    port = free_udp_tcp_port()
    log = (cfg.parent / "tango.log").open("ab")
    p = subprocess.Popen([sys.executable, "-m", "aoctl", "bridge", "tango", "--config", str(cfg), "--nodb",
                          "--port", str(port), "--allow-writes"], stdout=log, stderr=log)  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                proxy = tango.DeviceProxy(f"tango://127.0.0.1:{port}/aoctl/ao/1#dbase=no")
                proxy.ping()
                break
            except tango.DevFailed:
                assert time.monotonic() < deadline and p.poll() is None, (cfg.parent / "tango.log").read_text()[-2000:]
                time.sleep(0.5)
        seen, last = threading.Event(), [None]

        def on_running(event) -> None:
            if not event.err and event.attr_value is not None:
                last[0] = bool(event.attr_value.value)
                seen.set()

        eid = proxy.subscribe_event("LoopRunning", tango.EventType.CHANGE_EVENT, on_running)
        time.sleep(2.0)
        events = toggle_latency(daemon, seen, last, args.toggles)
        daemon.request("loop.start")
        reads = read_latency(lambda: proxy.read_attribute("LoopResidualWaves"), args.reads)
        proxy.unsubscribe_event(eid)
        cpu = cpu_share(p.pid, args.window)
    finally:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
    return {"event": percentiles(events), "read": percentiles(reads), "cpu_fraction_of_a_core": round(cpu, 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--toggles", type=int, default=40)
    ap.add_argument("--reads", type=int, default=500)
    ap.add_argument("--window", type=float, default=30.0)
    ap.add_argument("--bridges", nargs="*", default=["epics", "tango"])
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench" / "bridge_latency.json")
    args = ap.parse_args()
    results = {"machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cpus",
               "args": vars(args) | {"out": str(args.out)}}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        cfg = write_config(Path(tmp))
        p = start_process(cfg)
        try:
            wait_ready(cfg, p)
            with DaemonClient(load_config(cfg).daemon) as daemon:
                assert daemon.wait_job(daemon.request("interaction.measure")["job"])["state"] == "done"
                daemon.request("loop.start")
                for bridge in args.bridges:
                    status = read_latency(lambda: daemon.request("status"), args.reads)
                    run = {"epics": bench_epics, "tango": bench_tango}[bridge]
                    results[bridge] = run(cfg, daemon, args) | {"daemon_status": percentiles(status)}
                    print(bridge, json.dumps(results[bridge]), flush=True)
        finally:
            p.send_signal(signal.SIGTERM)
            p.wait(60)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
