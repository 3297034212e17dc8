"""Benchmark: wall time of a thin client verb (`aoctl status`) against a running daemon, beside the
floor of a Python process that imports what any client needs (`python -c "import zmq, pydantic"`).

    python bench/client_startup.py [--runs 10]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def timed(argv: list[str], runs: int) -> list[float]:
    out = []
    for _ in range(runs):
        t = time.perf_counter()
        subprocess.run(argv, check=True, capture_output=True)
        out.append(time.perf_counter() - t)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    args = ap.parse_args()
    from tests.daemon_rig import start_process, wait_ready, write_config

    with tempfile.TemporaryDirectory() as folder:
        cfg = write_config(Path(folder))
        daemon = start_process(cfg)
        try:
            wait_ready(cfg, daemon)
            floor = timed([sys.executable, "-c", "import zmq, pydantic"], args.runs)
            status = timed([sys.executable, "-m", "aoctl", "status", "--config", str(cfg)], args.runs)
            version = timed([sys.executable, "-m", "aoctl", "--version"], args.runs)
        finally:
            daemon.terminate()
            daemon.wait(60)
    for name, t in (("python -c 'import zmq, pydantic'", floor), ("aoctl --version", version),
                    ("aoctl status (daemon running)", status)):  # fmt: skip
        print(f"{name:34s} median {statistics.median(t):.3f} s, min {min(t):.3f} s, max {max(t):.3f} s")


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):  # as aoctl's entry points do; threads set in main
        main()
