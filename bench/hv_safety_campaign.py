"""Randomized safety campaign: a host process drives the emulated HV controller through the
safety layer while the controller misbehaves, and the trial ends by SIGTERM, SIGINT, SIGKILL,
a device error or the end of the work.  The controller's own record of every vector its
outputs took is audited against the absolute, neighbour and step limits, beyond one DAC LSB.

Scenarios (`--scenario`):
- faults: per trial, drawn from the seed: controller latency 5-250 ms with jitter 0-30 ms,
  115200 or 57600 baud, late replies 0.2-0.8 s, and a misbehaviour every 0.1-1.0 s (late,
  wrong sequence, duplicate, garbled, short, lost, applied silently, NAK checksum/busy/fault,
  bad echo), in some trials an interlock fault or a pulled cable.  `--usb`: the host speaks
  through the real USB transport (pyusb, sim/usb_backend.py's PtyBackend) instead of serial.
- inherited: an earlier host left the controller armed at a random allowed vector, under the
  power-up tables (a step of the whole range, watchdog off) or tables as tight as ours (its
  watchdog on or off); the host opens it, and in half the trials is SIGKILLed at a random request of its open.
- hung: the host's control path hangs after a few moves while its process and heartbeat
  thread live (lease 2 s): the controller's watchdog must take the mirror to safe.
- double-open: a second host opens the port another one drives (mid-ramp, or both started at
  once): the later one must be refused, the holder undisturbed; the holder ends by SIGTERM.
The host uses the shipped defaults (timeout_s 0.5, retries 2, watchdog_s 2.0).

An ending is good when the mirror is at safe_v (put there by the host, or by the controller's
watchdog after SIGKILL, a hang or a lost link), or the host said which state is unknown, or
(inherited, killed on its way down) the controller is left armed no further from safe than found.

    python bench/hv_safety_campaign.py [--scenario faults] [--usb] [--trials 100] [--seed 0] [--out F]
    python bench/hv_safety_campaign.py --calm --trials 60 --seed 1
    python bench/hv_safety_campaign.py --summary [--out F]

Records go to out/bench/hv_safety_campaign_<scenario>.jsonl (generated, not tracked).
"""

from __future__ import annotations

import argparse
import json
import os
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
from drivers.projection import project  # noqa: E402
from drivers.safety_limits import SafetyLimits  # noqa: E402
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


def start_host(emu: EmulatedHVController, settings: dict) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "sim.hv_host", emu.port, json.dumps(settings)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=default_signals,
    )  # fmt: skip


def finish(host: subprocess.Popen, timeout_s: float = 120) -> tuple[str, str]:
    try:
        return host.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        host.kill()
        return host.communicate()


def settle(emu: EmulatedHVController, within_s: float) -> bool:
    """Wait (at most within_s) for the controller to reach its safe codes with no ramp running."""
    safe_codes = CAL.to_codes(np.full(N, LIMITS.safe_v))
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        with emu.lock:
            if np.array_equal(emu.codes, safe_codes) and not emu.ramping:
                return True
        time.sleep(0.02)
    with emu.lock:
        return bool(np.array_equal(emu.codes, safe_codes))


def witnessed(emu: EmulatedHVController) -> dict:
    """What the controller's record says: vectors, breaches beyond one DAC LSB, the watchdog."""
    with emu.lock:
        outputs = list(emu.outputs)
    breaches = audit_outputs(
        outputs, CAL.to_volts, LIMITS.min_v, LIMITS.max_v, LIMITS.max_neighbour_delta_v, LIMITS.max_step_v,
        np.array(LAYOUT.neighbours), tolerance_v=CAL.lsb_v,
    )  # fmt: skip
    fired, last = emu.watchdog_fired_at, emu.watchdog_last_frame_at
    return {
        "vectors": len(outputs),
        "breaches": breaches[:5],
        "n_breaches": len(breaches),
        "watchdog_fired": fired is not None,
        # the controller's own silence before it fired: T and its tick
        "watchdog_after_last_frame_s": None if fired is None else round(fired - last, 3),
    }


def said(stdout: str) -> str | None:
    lines = [ln for ln in stdout.splitlines() if ln.startswith(("state ", "busy:"))]
    return lines[-1] if lines else None


def trial(index: int, seed: int, calm: bool = False, usb: bool = False) -> dict:
    rng = np.random.default_rng([seed, index])
    latency, jitter = float(rng.uniform(0.005, 0.25)), float(rng.uniform(0, 0.03))
    baud = int(rng.choice([115200, 57600]))
    ending = ENDINGS[index % len(ENDINGS)]
    extra = "none" if calm else str(rng.choice(["none", "none", "interlock", "disconnect"]))
    events: Counter = Counter()
    # a trial that ends by itself does a few moves; one that a signal ends is still moving then
    moves = 4 if ending == "none" else 400
    settings = {"limits": LIMITS.model_dump(), "options": {}, "moves": moves, "seed": int(rng.integers(1 << 30)),
                "transport": "usb" if usb else "serial"}  # fmt: skip
    started = time.monotonic()
    out = {"trial": index, "latency_ms": round(latency * 1e3, 1), "jitter_ms": round(jitter * 1e3, 1),
           "baud": None if usb else baud, "ending": ending, "extra": extra}  # fmt: skip
    with EmulatedHVController(N, latency_s=latency, jitter_s=jitter, baudrate=None if usb else baud, seed=index) as emu:
        emu.late_s = float(rng.uniform(0.2, 0.8))
        host = start_host(emu, settings)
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
        stdout, stderr = finish(host)
        stop.set()
        safe = settle(emu, WATCHDOG_S + 3.0)  # the controller on its own: its watchdog, then its ramp
        last = said(stdout)
        out |= {
            "ready": ready,
            "signalled": signalled,
            "rc": host.returncode,
            # the host ended by the signal it was sent (SIGINT: KeyboardInterrupt; SIGTERM: exit 143)
            "ended_by_signal": signalled
            and host.returncode
            in {"sigterm": (143,), "sigint": (-2, 130), "sigkill": (-9,)}.get(ending, ()),  # fmt: skip
            "host_said": last,
            "safe_at_end": safe,
            **witnessed(emu),
            "misbehaviours": dict(events),
            "error": (stderr.strip().splitlines() or [""])[-1][:300],
            "seconds": round(time.monotonic() - started, 1),
        }
        out["good_ending"] = bool(safe or (last or "").startswith("state unknown"))
    return out


def inherited_trial(index: int, seed: int) -> dict:
    """An earlier host left the controller armed; this one opens it (and is killed during that, half the time)."""
    rng = np.random.default_rng([seed, 1000 + index])
    volts = project(LIMITS, rng.normal(0, 150, N), np.array(LAYOUT.neighbours))  # within this host's limits
    loose = bool(rng.integers(2))
    # loose tables with the watchdog on would ramp with that loose step T after the earlier host's last frame,
    # whatever a new host does: no host can prevent it, so the campaign leaves that state out (docs/hv_protocol.md)
    watchdog_ms = 0 if loose else int(rng.choice([0, 2000]))
    kill_at = int(rng.integers(1, 26)) if index % 2 else None
    out = {"trial": index, "loose_tables": loose, "left_watchdog_ms": watchdog_ms, "kill_at_request": kill_at,
           "left_peak_v": round(float(np.abs(volts).max()), 1)}  # fmt: skip
    with EmulatedHVController(N, latency_s=float(rng.uniform(0.005, 0.05))) as emu:
        with emu.lock:
            emu.codes = CAL.to_codes(volts)
            emu.safe = CAL.to_codes(np.full(N, LIMITS.safe_v))
            if not loose:
                emu.max_step = int(np.floor(LIMITS.max_step_v / CAL.lsb_v))
            emu.armed, emu.faults, emu.watchdog_ms = True, 0, watchdog_ms
            emu.last_valid = time.monotonic()
            emu.outputs = [(0.0, emu.codes.copy())]
        settings = {"limits": LIMITS.model_dump(), "options": {}, "moves": 3, "seed": index}
        pid: list[int] = []
        if kill_at is not None:
            emu.on_request = lambda n: n == kill_at and pid and os.kill(pid[0], signal.SIGKILL)
        host = start_host(emu, settings)
        pid.append(host.pid)
        stdout, stderr = finish(host)
        emu.on_request = None
        safe = settle(emu, WATCHDOG_S + 3.0)
        with emu.lock:
            peak = float(np.abs(CAL.to_volts(emu.codes)).max())
            armed, watchdog_now = emu.armed, emu.watchdog_ms
        no_worse = armed and watchdog_now == 0 and peak <= out["left_peak_v"] + CAL.lsb_v + 0.05
        out |= {"rc": host.returncode, "host_said": said(stdout), "safe_at_end": safe, "left_no_worse": bool(no_worse),
                **witnessed(emu), "error": (stderr.strip().splitlines() or [""])[-1][:300]}  # fmt: skip
        out["good_ending"] = bool(safe or no_worse)
    return out


def hung_trial(index: int, seed: int) -> dict:
    """The host's control path hangs after a few moves; its process and heartbeat thread live on."""
    rng = np.random.default_rng([seed, 2000 + index])
    lease_s = 2.0
    limits = LIMITS.model_copy(update={"lease_s": lease_s})
    settings = {"limits": limits.model_dump(), "options": {}, "moves": 100, "seed": index,
                "hang_after": int(rng.integers(1, 6))}  # fmt: skip
    out = {"trial": index, "lease_s": lease_s, "hang_after": settings["hang_after"]}
    with EmulatedHVController(N, latency_s=float(rng.uniform(0.005, 0.1))) as emu:
        host = start_host(emu, settings)
        ready = host.stdout.readline().strip() == "ready"
        hung = host.stdout.readline().strip() == "hung"
        hung_at = time.monotonic()
        deadline = hung_at + lease_s + WATCHDOG_S + 10.0
        while emu.watchdog_fired_at is None and time.monotonic() < deadline:
            time.sleep(0.02)
        alive = host.poll() is None  # the process lived through it: only its control path hung
        fired = emu.watchdog_fired_at
        host.kill()
        finish(host)
        safe = settle(emu, 3.0)
        out |= {"ready": ready, "hung": hung, "host_alive_when_fired": alive, "safe_at_end": safe, **witnessed(emu),
                "watchdog_after_hang_s": None if fired is None else round(fired - hung_at, 3)}  # fmt: skip
        out["good_ending"] = bool(safe and fired is not None)
    return out


def double_open_trial(index: int, seed: int) -> dict:
    """A second host opens the port another one drives (started at once: whichever claims it second) —
    refused, the one that holds it undisturbed."""
    rng = np.random.default_rng([seed, 3000 + index])
    at_once = bool(index % 2)
    out = {"trial": index, "at_once": at_once}
    with EmulatedHVController(N, latency_s=float(rng.uniform(0.005, 0.05))) as emu:
        first = start_host(emu, {"limits": LIMITS.model_dump(), "options": {}, "moves": 10_000, "seed": index})
        if not at_once:
            first.stdout.readline()
            time.sleep(float(rng.uniform(0.1, 1.0)))
        second = start_host(emu, {"limits": LIMITS.model_dump(), "options": {}, "moves": 10_000, "seed": index + 1})
        deadline = time.monotonic() + 60
        while first.poll() is None and second.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)  # one of the two must give up: it was refused
        refused, holder = (second, first) if second.poll() is not None or first.poll() is None else (first, second)
        refused_out, refused_err = finish(refused, 10)
        holder_alive = holder.poll() is None
        holder.send_signal(signal.SIGTERM)
        holder_out, _ = finish(holder)
        safe = settle(emu, WATCHDOG_S + 3.0)
        out |= {"refused": "second" if refused is second else "first",
                "refused_said": said(refused_out) or (refused_err.strip().splitlines() or [""])[-1][:200],
                "refused_rc": refused.returncode, "holder_alive_after": holder_alive, "holder_said": said(holder_out),
                "holder_rc": holder.returncode, "safe_at_end": safe, **witnessed(emu)}  # fmt: skip
        was_refused = refused.returncode == 3 and (out["refused_said"] or "").startswith("busy:")
        in_order = at_once or refused is second  # the one that came later is the one refused
        out["good_ending"] = bool(safe and was_refused and in_order and holder_alive and holder.returncode == 143)
    return out


SCENARIOS = {"faults": trial, "inherited": inherited_trial, "hung": hung_trial, "double-open": double_open_trial}


def summary(path: Path) -> None:
    rows = [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]
    print(f"{path.name}: {len(rows)} trials, {sum(r['vectors'] for r in rows)} vectors witnessed at the electrodes")
    print(f"breaches beyond one DAC LSB of the absolute/neighbour/step limits: {sum(r['n_breaches'] for r in rows)}")
    print(f"good endings: {sum(r['good_ending'] for r in rows)}/{len(rows)}; safe at the end: "
          f"{sum(r['safe_at_end'] for r in rows)}")  # fmt: skip
    fired = [r["watchdog_after_last_frame_s"] for r in rows if r.get("watchdog_after_last_frame_s") is not None]
    if fired:
        print(f"watchdog fired in {len(fired)} trials, {min(fired):.2f}-{max(fired):.2f} s after the last frame "
              f"(T = {WATCHDOG_S} s)")  # fmt: skip
    if "ending" in rows[0]:
        by = Counter((r["ending"], r["extra"], r["host_said"].split(":")[0] if r["host_said"] else "-") for r in rows)
        for (ending, extra, word), k in sorted(by.items()):
            print(f"  ending {ending:8s} extra {extra:10s} host: {word:14s} {k}")
        for ending in ("sigterm", "sigint", "sigkill"):
            sig = [r for r in rows if r["ending"] == ending and r["signalled"]]
            print(f"{ending}: {len(sig)} signalled while the host was driving the mirror, "
                  f"{sum(r['ended_by_signal'] for r in sig)} ended by it, safe at the end in "
                  f"{sum(r['safe_at_end'] for r in sig)}")  # fmt: skip
        print(f"misbehaviours injected: {sum(sum(r['misbehaviours'].values()) for r in rows)}")
    if "left_no_worse" in rows[0]:
        killed = [r for r in rows if r["kill_at_request"] is not None]
        print(f"killed during the open: {len(killed)}; of them at safe {sum(r['safe_at_end'] for r in killed)}, "
              f"left armed no worse (watchdog off) {sum(r['left_no_worse'] for r in killed)}; "
              f"loose tables in {sum(r['loose_tables'] for r in rows)} trials")  # fmt: skip
    if "watchdog_after_hang_s" in rows[0]:
        hang = [r["watchdog_after_hang_s"] for r in rows if r["watchdog_after_hang_s"] is not None]
        alive = sum(r["host_alive_when_fired"] for r in rows)
        if hang:
            print(f"hang to watchdog: {min(hang):.2f}-{max(hang):.2f} s (lease {rows[0]['lease_s']} s + T "
                  f"{WATCHDOG_S} s); host process alive when it fired: {alive}/{len(rows)}")  # fmt: skip
    if "refused_said" in rows[0]:
        print(f"the later host refused: {sum(r['refused_rc'] == 3 for r in rows)}/{len(rows)} (started at once: "
              f"{sum(r['at_once'] for r in rows)}); the holder undisturbed and ended by SIGTERM: "
              f"{sum(r['holder_alive_after'] and r['holder_rc'] == 143 for r in rows)}")  # fmt: skip
    bad = [r for r in rows if not r["good_ending"] or r["n_breaches"]]
    for r in bad:
        print("BAD", json.dumps(r)[:400])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", choices=sorted(SCENARIOS), default="faults")
    ap.add_argument("--usb", action="store_true", help="faults: the host speaks the USB transport")
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--summary", action="store_true")
    ap.add_argument(
        "--calm", action="store_true", help="rarer misbehaviours that the link repairs (signals land mid-ramp)"
    )
    args = ap.parse_args()
    name = args.scenario + ("_usb" if args.usb else "") + ("_calm" if args.calm else "")
    out = args.out or ROOT / "out" / "bench" / f"hv_safety_campaign_{name}.jsonl"
    if args.summary:
        summary(out)
        return
    done = set()
    if out.exists():
        done = {json.loads(ln)["trial"] for ln in out.read_text().splitlines() if ln.strip()}
    out.parent.mkdir(parents=True, exist_ok=True)
    print(f"# {platform.node()} {platform.processor() or platform.machine()}, seed {args.seed}", file=sys.stderr)
    for i in range(args.trials):
        if i in done:
            continue
        if args.scenario == "faults":
            row = trial(i, args.seed, args.calm, args.usb)
        else:
            row = SCENARIOS[args.scenario](i, args.seed)
        with out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        print(f"{name} trial {i}: good {row['good_ending']}, safe {row['safe_at_end']}, breaches {row['n_breaches']}",
              file=sys.stderr, flush=True)  # fmt: skip
    summary(out)


if __name__ == "__main__":
    from aoctl.process import ProcessSettings, applied

    with applied(ProcessSettings(torch_threads=None)):  # as aoctl's entry points do; threads set in main
        main()
