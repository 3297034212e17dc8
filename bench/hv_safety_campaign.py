"""Randomized safety campaign: a host process drives the emulated HV controller through the
safety layer while the controller misbehaves, and the trial ends by SIGTERM, SIGINT, SIGKILL,
a device error or the end of the work.  The controller's own record of every vector its
outputs took is audited against the absolute, neighbour and step limits.

Per trial, drawn from the seed: controller latency 5-250 ms with jitter 0-30 ms, 115200 or
57600 baud, late replies 0.2-0.8 s, and a misbehaviour every 0.1-1.0 s (late, wrong sequence,
duplicate, garbled, short, lost, applied silently, NAK checksum/busy/fault, bad echo), in some
trials an interlock fault or a pulled cable.  The host uses the shipped defaults
(timeout_s 0.5, retries 2, watchdog_s 2.0).

An ending is good when the mirror is at safe_v (put there by the host, or by the controller's
watchdog after SIGKILL or a lost link) or the host said which state is unknown.

    python bench/hv_safety_campaign.py [--trials 100] [--seed 0] [--out bench/results/hv_safety_campaign.jsonl]
    python bench/hv_safety_campaign.py --calm --trials 60 --out bench/results/hv_safety_campaign_calm.jsonl
    python bench/hv_safety_campaign.py --summary [--out ...]
"""

from __future__ import annotations

import argparse
import json
import platform
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.dac import ChannelCalibration  # noqa: E402
from drivers.mirror import ElectrodeLayout  # noqa: E402
from drivers.safety import SafetyLimits  # noqa: E402
from sim.electrode_audit import audit_outputs  # noqa: E402
from sim.hv_emulator import EmulatedHVController  # noqa: E402

LAYOUT = ElectrodeLayout()
N = LAYOUT.n_electrodes
LIMITS = SafetyLimits(min_v=-250, max_v=250, max_neighbour_delta_v=150, max_step_v=50, step_interval_s=0.005)
CAL = ChannelCalibration.uniform(N, -300, 300)
MODES = ["late", "wrong_seq", "duplicate", "garbled", "short", "no_reply", "apply_silently",
         "nak_checksum", "nak_busy", "nak_fault", "bad_echo"]  # fmt: skip
ENDINGS = ["sigterm", "sigint", "sigkill", "none"]
WATCHDOG_S = 2.0


def default_signals() -> None:
    """In the host: SIGINT and SIGTERM at their defaults, even if this campaign runs in the background
    of a shell (which starts it with SIGINT ignored, and the host would inherit that)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def chaos(
    emu: EmulatedHVController, rng: np.random.Generator, stop: threading.Event, events: Counter, calm: bool
) -> None:
    """Misbehaviours at random times; `calm`: rarer, and only those the link repairs by itself."""
    weights = np.array([0.0 if m == "nak_fault" and calm else 1.0 if m == "nak_fault" else 3.0 for m in MODES])
    low, high = (1.0, 4.0) if calm else (0.1, 1.0)
    while not stop.wait(rng.uniform(low, high)):
        mode = str(rng.choice(MODES, p=weights / weights.sum()))
        emu.misbehave(mode)
        events[mode] += 1


def trial(index: int, seed: int, calm: bool = False) -> dict:
    rng = np.random.default_rng([seed, index])
    latency, jitter = float(rng.uniform(0.005, 0.25)), float(rng.uniform(0, 0.03))
    baud = int(rng.choice([115200, 57600]))
    ending = ENDINGS[index % len(ENDINGS)]
    extra = "none" if calm else str(rng.choice(["none", "none", "interlock", "disconnect"]))
    events: Counter = Counter()
    # a trial that ends by itself does a few moves; one that a signal ends is still moving then
    moves = 4 if ending == "none" else 400
    settings = {"limits": LIMITS.model_dump(), "options": {}, "moves": moves, "seed": int(rng.integers(1 << 30))}
    started = time.monotonic()
    out = {"trial": index, "latency_ms": round(latency * 1e3, 1), "jitter_ms": round(jitter * 1e3, 1),
           "baud": baud, "ending": ending, "extra": extra}  # fmt: skip
    with EmulatedHVController(N, latency_s=latency, jitter_s=jitter, baudrate=baud, seed=index) as emu:
        emu.late_s = float(rng.uniform(0.2, 0.8))
        host = subprocess.Popen(
            [sys.executable, "-m", "sim.hv_host", emu.port, json.dumps(settings)],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=default_signals,
        )  # fmt: skip
        ready = host.stdout.readline().strip() == "ready"
        stop = threading.Event()
        thread = threading.Thread(target=chaos, args=(emu, rng, stop, events, calm), daemon=True)
        thread.start()
        t_end = float(rng.uniform(0.3, 6.0))
        t0 = time.monotonic()
        if extra != "none":
            time.sleep(t_end * rng.uniform(0.2, 0.9))
            if extra == "interlock":
                emu.raise_fault(3, time.monotonic(), persists=False)
            else:
                emu.disconnected = True  # the cable is pulled: the emulator closes its side
        time.sleep(max(0.0, t_end - (time.monotonic() - t0)))
        signalled = host.poll() is None and ending != "none"
        if signalled:
            host.send_signal({"sigterm": signal.SIGTERM, "sigint": signal.SIGINT, "sigkill": signal.SIGKILL}[ending])
        killed_at = time.monotonic()
        try:
            stdout, stderr = host.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            host.kill()
            stdout, stderr = host.communicate()
        stop.set()
        host_ended = time.monotonic()
        # the controller on its own: its watchdog, then its ramp
        settle_deadline = host_ended + WATCHDOG_S + 3.0
        safe_codes = CAL.to_codes(np.full(N, LIMITS.safe_v))
        while time.monotonic() < settle_deadline:
            if np.array_equal(emu.codes, safe_codes) and not emu.ramping:
                break
            time.sleep(0.02)
        safe = bool(np.array_equal(emu.codes, safe_codes))
        said = [ln for ln in stdout.splitlines() if ln.startswith("state ")]
        breaches = audit_outputs(
            emu.outputs, CAL.to_volts, LIMITS.min_v, LIMITS.max_v, LIMITS.max_neighbour_delta_v, LIMITS.max_step_v,
            np.array(LAYOUT.neighbours),
        )  # fmt: skip
        watchdog_after = None if emu.watchdog_fired_at is None else emu.watchdog_fired_at - killed_at
        out |= {
            "ready": ready,
            "signalled": signalled,
            "rc": host.returncode,
            # the host ended by the signal it was sent (SIGINT: KeyboardInterrupt; SIGTERM: exit 143)
            "ended_by_signal": signalled
            and host.returncode
            in {"sigterm": (143,), "sigint": (-2, 130), "sigkill": (-9,)}.get(ending, ()),  # fmt: skip
            "host_said": said[-1] if said else None,
            "safe_at_end": safe,
            "watchdog_fired": emu.watchdog_fired_at is not None,
            "watchdog_after_end_s": None if watchdog_after is None else round(watchdog_after, 3),
            "vectors": len(emu.outputs),
            "breaches": breaches[:5],
            "n_breaches": len(breaches),
            "misbehaviours": dict(events),
            "error": (stderr.strip().splitlines() or [""])[-1][:300],
            "seconds": round(time.monotonic() - started, 1),
        }
        unknown_said = bool(said) and said[-1].startswith("state unknown")
        out["good_ending"] = bool(safe or unknown_said)
    return out


def summary(path: Path) -> None:
    rows = [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]
    print(f"{len(rows)} trials, {sum(r['vectors'] for r in rows)} vectors at the electrodes")
    print(f"breaches of absolute/neighbour/step limits: {sum(r['n_breaches'] for r in rows)}")
    print(f"good endings: {sum(r['good_ending'] for r in rows)}/{len(rows)}; safe at the end: "
          f"{sum(r['safe_at_end'] for r in rows)}")  # fmt: skip
    by = Counter((r["ending"], r["extra"], r["host_said"].split(":")[0] if r["host_said"] else "-") for r in rows)
    for (ending, extra, said), k in sorted(by.items()):
        print(f"  ending {ending:8s} extra {extra:10s} host: {said:14s} {k}")
    for ending in ("sigterm", "sigint", "sigkill"):
        sig = [r for r in rows if r["ending"] == ending and r["signalled"]]
        print(f"{ending}: {len(sig)} signalled while the host was driving the mirror, "
              f"{sum(r['ended_by_signal'] for r in sig)} ended by it, safe at the end in "
              f"{sum(r['safe_at_end'] for r in sig)}")  # fmt: skip
    kills = [r for r in rows if r["ending"] == "sigkill" and r["signalled"]]
    if kills:
        after = [r["watchdog_after_end_s"] for r in kills if r["watchdog_after_end_s"] is not None]
        print(
            f"SIGKILL: {len(kills)} trials, watchdog fired in {len(after)}, {min(after):.2f}-{max(after):.2f} s "
            f"after the kill (T = {WATCHDOG_S} s); safe at the end in {sum(r['safe_at_end'] for r in kills)}"
        )
    lat = [r["latency_ms"] for r in rows]
    print(f"latency {min(lat):.0f}-{max(lat):.0f} ms; misbehaviours injected: "
          f"{sum(sum(r['misbehaviours'].values()) for r in rows)}")  # fmt: skip
    bad = [r for r in rows if not r["good_ending"] or r["n_breaches"]]
    for r in bad:
        print("BAD", json.dumps(r)[:400])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "hv_safety_campaign.jsonl")
    ap.add_argument("--summary", action="store_true")
    ap.add_argument(
        "--calm", action="store_true", help="rarer misbehaviours that the link repairs (signals land mid-ramp)"
    )
    args = ap.parse_args()
    if args.summary:
        summary(args.out)
        return
    done = set()
    if args.out.exists():
        done = {json.loads(ln)["trial"] for ln in args.out.read_text().splitlines() if ln.strip()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    print(f"# {platform.node()} {platform.processor() or platform.machine()}, seed {args.seed}", file=sys.stderr)
    for i in range(args.trials):
        if i in done:
            continue
        row = trial(i, args.seed, args.calm)
        with args.out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        print(f"trial {i}: {row['ending']}/{row['extra']} lat {row['latency_ms']} ms -> safe {row['safe_at_end']}, "
              f"host {row['host_said']}, breaches {row['n_breaches']}", file=sys.stderr, flush=True)  # fmt: skip
    summary(args.out)


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):  # as aoctl's entry points do; threads set in main
        main()
