"""Randomized campaign against `aoctl serve` as a facility client would meet it.

Phases (each a separate daemon process on the fast simulated bench of tests/daemon_rig.py):
  load     8 clients poll status while one holds control and changes the gain, loop closed:
           status round-trip percentiles
  hang     a subscriber to every topic, full unbinned frames on at every loop step, hangs
           (SIGSTOP) for --hang-s: the daemon's RSS growth
  kill     kill -9 at a random moment of each job (interaction.measure, diversity.acquire,
           calibrate), --kills times each: the restart is clean and the reference is the last
           one acknowledged (or one the calibration saved)
  corrupt  state.json and matrices.npz corrupted in every way below: the start is refused with
           one line on stderr, exit 2, and the file is left as it was
  sigterm  SIGTERM at a random moment (--sigterm-window s) of a calibration, --sigterms times: the
           time from the signal to the exit, the exit code, the mirror's last command (safe?)

    python bench/daemon_campaign.py [--hang-s 300] [--kills 3] [--seed 0] [--phases load hang kill corrupt]
                                    [--sigterms 10 --sigterm-window 30]
Results: out/bench/daemon_campaign.json.
"""

from __future__ import annotations

import argparse
import json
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
from aoctl.daemon.client import DaemonClient, DaemonError  # noqa: E402
from tests.daemon_rig import start_process, wait_ready, write_config  # noqa: E402

HUNG = """
import os, signal, sys
from aoctl.config import load_config
from aoctl.daemon.client import subscribe
for topic, m in subscribe(load_config(sys.argv[1]).daemon, [""], timeout_s=60):
    if topic == "frame":
        print("ready", flush=True)
        os.kill(os.getpid(), signal.SIGSTOP)
"""


POLLER = """
import json, sys, time
sys.path.insert(0, sys.argv[1])
from aoctl.config import load_config
from daemon_campaign import poll_status
latencies = []
poll_status(load_config(sys.argv[2]), time.monotonic() + float(sys.argv[3]), latencies)
print(json.dumps(latencies))
"""


def poll_status(config, stop_at: float, latencies: list[float]) -> None:
    """`status` every 5 ms until `stop_at` (monotonic s); each round trip (s) appended to `latencies`."""
    with DaemonClient(config.daemon) as c:
        while time.monotonic() < stop_at:
            t = time.perf_counter()
            c.request("status")
            latencies.append(time.perf_counter() - t)
            time.sleep(0.005)


def rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def stop(p: subprocess.Popen) -> int:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
    return p.wait(60)


def daemon(folder: Path, realtime: bool = False):
    # realtime: the simulated cameras deliver frames at their frame rates, as hardware paces a lab's loop
    cfg = write_config(folder, "[sim.timing]\nrealtime = true\n" if realtime else "")
    p = start_process(cfg)
    wait_ready(cfg, p)
    return cfg, p, load_config(cfg)


def phase_load(folder: Path, seconds: float, processes: bool = False, realtime: bool = False) -> dict:
    cfg, p, config = daemon(folder, realtime)
    try:
        with DaemonClient(config.daemon) as c:
            assert c.wait_job(c.request("interaction.measure")["job"])["state"] == "done"
            c.request("loop.start")
        latencies: list[float] = []
        refused = [0]
        stop_at = time.monotonic() + seconds

        def poll() -> None:
            if processes:  # a client process of its own: its own interpreter lock, as separate clients have
                bench = str(Path(__file__).resolve().parent)
                out = subprocess.run(
                    [sys.executable, "-c", POLLER, bench, str(cfg), str(stop_at - time.monotonic())],
                    capture_output=True, text=True, check=True,
                )  # fmt: skip
                latencies.extend(json.loads(out.stdout))
                return
            poll_status(config, stop_at, latencies)

        def control() -> None:
            with DaemonClient(config.daemon) as c:
                c.request("control.take")
                while time.monotonic() < stop_at:
                    c.request("loop.gain", gain=float(np.random.uniform(0.3, 0.6)))
                    time.sleep(0.2)
                c.request("control.release")

        def intruder() -> None:
            with DaemonClient(config.daemon) as c:
                time.sleep(1.0)
                while time.monotonic() < stop_at:
                    try:
                        c.request("loop.gain", gain=0.1)
                    except DaemonError:
                        refused[0] += 1
                    time.sleep(0.5)

        threads = [threading.Thread(target=poll) for _ in range(8)]
        threads += [threading.Thread(target=control), threading.Thread(target=intruder)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        ms = np.array(latencies) * 1e3
        return {"requests": len(ms), "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
                "max_ms": float(ms.max()), "intruder_refused": refused[0]}  # fmt: skip
    finally:
        stop(p)


def phase_hang(folder: Path, seconds: float) -> dict:
    cfg, p, config = daemon(folder)
    sub = None
    try:
        with DaemonClient(config.daemon) as c:
            assert c.wait_job(c.request("interaction.measure")["job"])["state"] == "done"
            c.request("loop.start")
            c.request("telemetry.frames", wfs_every=1, binning=1)
            sub = subprocess.Popen([sys.executable, "-c", HUNG, str(cfg)], stdout=subprocess.PIPE, text=True, cwd=ROOT)
            assert sub.stdout.readline().strip() == "ready"
            time.sleep(2.0)
            start, steps0 = rss_mb(p.pid), c.request("status")["loop"]["steps"]
            peak = start
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                time.sleep(1.0)
                peak = max(peak, rss_mb(p.pid))
            status = c.request("status")
        return {"seconds": seconds, "frames_published": status["loop"]["steps"] - steps0,
                "frame_mb": 4.0, "rss_start_mb": start, "rss_peak_mb": peak, "growth_mb": peak - start,
                "dropped_counted": status["telemetry"]["dropped"]}  # fmt: skip
    finally:
        if sub is not None:
            sub.kill()
        stop(p)


def phase_kill(folder: Path, kills: int, rng: np.random.Generator) -> dict:
    outcomes = []
    for job in ("interaction.measure", "diversity.acquire", "calibrate"):
        for k in range(kills):
            sub = folder / f"{job}-{k}"
            cfg, p, config = daemon(sub)
            acknowledged = [0.0, 0.0, 0.0, round(float(rng.uniform(-0.03, 0.03)), 4)]
            with DaemonClient(config.daemon) as c:
                if job != "interaction.measure":
                    assert c.wait_job(c.request("interaction.measure")["job"])["state"] == "done"
                c.request("reference.set", coefficients=acknowledged)
                c.request(job, **({"iterations": 2} if job == "calibrate" else {}))
                time.sleep(float(rng.uniform(0.2, 5.0)))
            p.kill()
            p.wait(30)
            restart = start_process(cfg)
            try:
                wait_ready(cfg, restart, timeout_s=120)
                with DaemonClient(config.daemon) as c:
                    ref = c.request("reference.get")
                clean = True
                kept = ref["source"] == "calibration" or np.allclose(ref["coefficients"][:4], acknowledged)
            except RuntimeError as e:  # refused: it must say why in one line
                clean, kept = False, None
                ref = {"error": str(e)[-300:]}
            finally:
                code = stop(restart)
            outcomes.append({"job": job, "clean_restart": clean, "reference_kept": kept, "exit": code,
                             "source": ref.get("source")})  # fmt: skip
    return {"trials": len(outcomes), "clean": sum(o["clean_restart"] for o in outcomes),
            "reference_kept": sum(bool(o["reference_kept"]) for o in outcomes), "outcomes": outcomes}  # fmt: skip


FAST_ONLY = (
    "pitch_um = 272.0",
    "photons = 1.2e6",
    "samples_per_lenslet = 16",
    "frames_per_plane = 1",
    "max_steps = 15",
)


def default_bench_daemon(folder: Path):
    """As `daemon`, on the default simulated bench (paper geometry, shipped calibration settings)."""
    cfg = write_config(folder)
    cfg.write_text("\n".join(x for x in cfg.read_text().splitlines() if x.strip() not in FAST_ONLY) + "\n")
    p = start_process(cfg)
    wait_ready(cfg, p, timeout_s=180)
    return cfg, p, load_config(cfg)


def phase_sigterm(
    folder: Path, trials: int, window_s: float, rng: np.random.Generator, fast: bool, modes: int | None
) -> dict:
    outcomes = []
    for k in range(trials):
        cfg, p, config = (daemon if fast else default_bench_daemon)(folder / f"sigterm-{k}")
        with DaemonClient(config.daemon) as c:
            assert c.wait_job(c.request("interaction.measure")["job"])["state"] == "done"
            c.request("loop.start")
            job = c.request("calibrate", iterations=3, **({} if modes is None else {"modes": modes}))["job"]
            time.sleep(float(rng.uniform(0.5, window_s)))
            info = c.request("job.status", job=job)
        t = time.monotonic()
        p.send_signal(signal.SIGTERM)
        code = p.wait(120)
        took = time.monotonic() - t
        commands = [json.loads(x) for x in (folder / f"sigterm-{k}" / "mirror-commands.jsonl").read_text().splitlines()]
        last = commands[-1]
        marks = _log_marks(folder / f"sigterm-{k}" / "serve.log")
        outcomes.append({"exit": code, "stop_s": round(took, 3), "job_state": info["state"],
                         "job_message": info["message"], "safe": "safe" in last["reason"]
                         and bool(np.allclose(last["volts"], 0.0)), **marks})  # fmt: skip
    running = [o for o in outcomes if o["job_state"] == "running"]

    def spread(key: str) -> dict | None:
        values = [o[key] for o in running if o.get(key) is not None]
        return {"median": round(float(np.median(values)), 3), "max": max(values)} if values else None

    return {"trials": trials, "clean_exits": sum(o["exit"] == 0 for o in outcomes),
            "ended_safe": sum(o["safe"] for o in outcomes), "during_a_job": len(running),
            "to_exit_s": spread("stop_s"), "to_job_ended_s": spread("job_ended_s"),
            "to_mirror_safe_s": spread("mirror_safe_s"), "outcomes": outcomes}  # fmt: skip


def _log_marks(log: Path) -> dict:
    """Seconds from the SIGTERM line of serve.log to the job's end and to "mirror safe, devices closed"."""
    from datetime import datetime

    def at(line: str) -> float:
        return datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()

    lines = log.read_text().splitlines()
    signal_at = next((at(x) for x in lines if "signal SIGTERM" in x), None)
    ended = next((at(x) for x in lines if "calibrate job" in x and ("cancelled" in x or "done" in x)), None)
    safe = next((at(x) for x in lines if "mirror safe, devices closed" in x), None)
    if signal_at is None:
        return {}
    return {"job_ended_s": None if ended is None or ended < signal_at else round(ended - signal_at, 3),
            "mirror_safe_s": None if safe is None else round(safe - signal_at, 3)}  # fmt: skip


GOOD_STATE = '{"version": 1, "reference": {"time": 1, "coefficients": [0, 0, 0, 0.01], "source": "set"}}'
CORRUPT_STATE = {
    "truncated": GOOD_STATE[:40],
    "not json": "reference = 0.01",
    "empty": "",
    "an array": "[1, 2, 3]",
    "wrong version": GOOD_STATE.replace('"version": 1', '"version": 9'),
    "nan": GOOD_STATE.replace("0.01", "NaN"),
    "infinity": GOOD_STATE.replace("0.01", "Infinity"),
    "1e6 waves": GOOD_STATE.replace("0.01", "1e6"),
    "a string": GOOD_STATE.replace("0.01", '"0.01"'),
    "unknown key": GOOD_STATE.replace('"version": 1', '"version": 1, "extra": 1'),
    "missing key": '{"version": 1, "reference": {"time": 1, "source": "set"}}',
    "binary": "\x00\xff\xfe garbage",
}


def _matrices(kind: str, path: Path) -> None:
    n_slopes, n_el = 10, 49
    interaction, control = np.ones((n_slopes, n_el)), np.ones((n_el, n_slopes))
    if kind == "garbage":
        path.write_bytes(b"PK\x03\x04 not really a zip")
        return
    if kind == "shapes":
        control = np.ones((3, 3))
    if kind == "nan":
        control[0, 0] = np.nan
    np.savez(path, interaction=interaction, control=control, modes_kept=5, time=1.0)
    if kind == "truncated":
        path.write_bytes(path.read_bytes()[:100])


def phase_corrupt(folder: Path) -> dict:
    outcomes = []
    cases = [("state.json", k, v) for k, v in CORRUPT_STATE.items()]
    cases += [("matrices.npz", k, None) for k in ("garbage", "truncated", "shapes", "nan")]
    for i, (name, kind, text) in enumerate(cases):
        sub = folder / f"corrupt-{i}"
        cfg = write_config(sub)
        state = sub / "state"
        state.mkdir(parents=True, exist_ok=True)
        target = state / name
        if text is not None:
            target.write_text(text)
        else:
            _matrices(kind, target)
        before = target.read_bytes()
        proc = subprocess.Popen([sys.executable, "-m", "aoctl", "serve", "--config", str(cfg)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)  # fmt: skip
        try:
            _, stderr = proc.communicate(timeout=60)
            code = proc.returncode
        except subprocess.TimeoutExpired:  # it started on the corrupted file
            proc.kill()
            _, stderr = proc.communicate()
            code = "started"
        lines = [x for x in stderr.splitlines() if x.strip()]
        outcomes.append({"file": name, "kind": kind, "exit": code, "stderr_lines": len(lines),
                         "last_line": lines[-1][-200:] if lines else "",
                         "untouched": target.read_bytes() == before})  # fmt: skip
    good = [o for o in outcomes if o["exit"] == 2 and o["untouched"] and o["stderr_lines"] == 1]
    return {"cases": len(outcomes), "refused_exit_2": sum(o["exit"] == 2 for o in outcomes),
            "untouched": sum(o["untouched"] for o in outcomes), "good": len(good), "outcomes": outcomes}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hang-s", type=float, default=300.0)
    ap.add_argument("--load-s", type=float, default=30.0)
    ap.add_argument("--kills", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sigterms", type=int, default=10)
    ap.add_argument("--sigterm-window", type=float, default=30.0, help="s after the calibration's start")
    ap.add_argument("--sigterm-fast", action="store_true", help="sigterm on the fast test bench, not the default one")
    ap.add_argument("--sigterm-modes", type=int, help="sigterm: the calibration's modes (default: config's)")
    ap.add_argument("--phases", nargs="*", default=["load", "hang", "kill", "corrupt"])
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench" / "daemon_campaign.json")
    ap.add_argument("--realtime", action="store_true", help="load: cameras at their frame rates (simulated clock off)")
    ap.add_argument(
        "--client-processes", action="store_true", help="load: each polling client a process of its own (not a thread)"
    )
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    results = {"machine": f"{platform.node()} {platform.machine()}", "args": vars(args) | {"out": str(args.out)}}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for phase in args.phases:
            t = time.monotonic()
            if phase == "load":
                results["load"] = phase_load(folder / "load", args.load_s, args.client_processes, args.realtime)
            elif phase == "hang":
                results["hang"] = phase_hang(folder / "hang", args.hang_s)
            elif phase == "kill":
                results["kill"] = phase_kill(folder / "kill", args.kills, rng)
            elif phase == "sigterm":
                results["sigterm"] = phase_sigterm(
                    folder / "sigterm", args.sigterms, args.sigterm_window, rng, args.sigterm_fast, args.sigterm_modes
                )
            elif phase == "corrupt":
                results["corrupt"] = phase_corrupt(folder / "corrupt")
            summary = {k: v for k, v in results[phase].items() if k != "outcomes"}
            print(f"{phase} ({time.monotonic() - t:.0f} s): {json.dumps(summary)}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):  # as aoctl's entry points do; threads set in main
        main()
