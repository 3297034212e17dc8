"""Benchmark: what the live web view costs the loop — loop rate with the view off, and on with a page open.

`aoctl serve` on the default simulated bench (paper geometry), loop closed. "on" serves the web view
([daemon.web], its default refresh) and reads its event stream as a browser would, for the whole window.
The loop rate is the steps counted over the window. Repeats alternate off and on.

    python bench/web_cost.py [--window 20] [--repeats 3]
Results are appended to out/bench/web_cost.jsonl.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from daemon_latency import free_port, start, stop  # noqa: E402

from aoctl.config import load_config  # noqa: E402
from aoctl.daemon.client import DaemonClient  # noqa: E402


def read_stream(url: str, until: float, counts: list[int]) -> None:
    with urllib.request.urlopen(url + "api/stream", timeout=10) as r:
        for line in r:
            if line.startswith(b"data: "):
                counts[0] += 1
            if time.monotonic() > until:
                return


def one(window_s: float, web: bool) -> dict:
    with tempfile.TemporaryDirectory() as folder:
        port = free_port()
        p, cfg = start(Path(folder), 10.0, extra=f"[daemon.web]\nenabled = true\nport = {port}\n" if web else "")
        config = load_config(cfg)
        counts = [0]
        reader = None
        try:
            if web:
                until = time.monotonic() + window_s + 2
                reader = threading.Thread(target=read_stream, args=(f"http://127.0.0.1:{port}/", until, counts))
                reader.start()
                time.sleep(2.0)
            with DaemonClient(config.daemon) as c:
                s0, t0 = c.request("status")["loop"]["steps"], time.monotonic()
                time.sleep(window_s)
                s1, t1 = c.request("status")["loop"]["steps"], time.monotonic()
        finally:
            if reader is not None:
                reader.join(30)
            stop(p)
        return {"web": web, "loop_rate_hz": (s1 - s0) / (t1 - t0), "snapshots_read": counts[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench" / "web_cost.jsonl")
    args = ap.parse_args()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for k in range(args.repeats):
        for web in (False, True):
            r = one(args.window, web) | {"repeat": k, "window_s": args.window, "machine": platform.machine(),
                                         "time": time.time()}  # fmt: skip
            print(json.dumps(r), flush=True)
            with args.out.open("a") as f:
                f.write(json.dumps(r) + "\n")


if __name__ == "__main__":
    main()
