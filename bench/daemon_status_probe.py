"""Benchmark: where the daemon's status round trip goes under load — loop off, loop on, one client.

One `aoctl serve` on the fast simulated bench of tests/daemon_rig.py; N client threads each send
`status` every 5 ms for a while; p50, p99 and max of the round trip, with the loop stopped and
running, then with a single client.

    python bench/daemon_status_probe.py [--seconds 10] [--clients 8]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from daemon_campaign import daemon, poll_status, stop  # noqa: E402

from aoctl.daemon.client import DaemonClient  # noqa: E402


def load(config, seconds: float, clients: int) -> str:
    latencies: list[float] = []
    stop_at = time.monotonic() + seconds
    threads = [threading.Thread(target=poll_status, args=(config, stop_at, latencies)) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ms = np.array(latencies) * 1e3
    p50, p99 = np.percentile(ms, [50, 99])
    return f"{len(ms)} requests, p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {ms.max():.1f} ms"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--clients", type=int, default=8)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        _, p, config = daemon(Path(folder))
        try:
            print(f"loop off, {args.clients} clients: {load(config, args.seconds, args.clients)}", flush=True)
            with DaemonClient(config.daemon) as c:
                c.wait_job(c.request("interaction.measure")["job"])
                c.request("loop.start")
            print(f"loop on, {args.clients} clients: {load(config, args.seconds, args.clients)}", flush=True)
            print(f"loop on, 1 client: {load(config, args.seconds / 2, 1)}", flush=True)
        finally:
            stop(p)


if __name__ == "__main__":
    main()
