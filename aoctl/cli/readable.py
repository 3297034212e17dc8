"""Readable lines for people at a terminal: telemetry messages and the daemon's histories."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from aoctl.core.estimate import format_strehl
from aoctl.core.optics.metrics import wavefront_rms


def local_time(t: float | None) -> str:
    return "-" if not t else time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t))


def _num(x: Any, fmt: str = ".3g") -> str:
    return "-" if x is None else format(x, fmt) if isinstance(x, int | float) else str(x)


def telemetry_line(topic: str, m: dict) -> str:
    """One line per telemetry message: local time, topic, what it says."""
    head = f"{local_time(m.get('time'))[11:]} {topic:11s}"
    if topic == "loop":
        state = "running" if m.get("running") else "stopped"
        return (f"{head} {state} step {m.get('steps')} residual {_num(m.get('residual_rms_waves'))} waves "
                f"({_num(m.get('residual_rms_px'))} px) {_num(m.get('rate_hz'), '.1f')} Hz "
                f"latency {_num(m.get('latency_ms'), '.2f')} ms gain {_num(m.get('gain'))}")  # fmt: skip
    if topic == "event":
        return f"{head} {m.get('level', ''):7s} {m.get('kind', '')}: {m.get('message', '')}"
    if topic == "frame":
        pixels = m.get("pixels")
        shape = "x".join(map(str, pixels.shape)) if isinstance(pixels, np.ndarray) else m.get("shape")
        return (f"{head} {m.get('camera', '')} frame {m.get('frame_number', '')} {shape} binned "
                f"{m.get('binning', '')} exposure {_num(m.get('exposure_s'))} s")  # fmt: skip
    if topic == "job":
        return f"{head} job {m.get('job')} ({m.get('kind')}) {m.get('state')}" + (
            f": {m['error'].get('message', '')}" if isinstance(m.get("error"), dict) else ""
        )
    if topic == "calibration":
        if m.get("state") == "iteration":
            strehl = format_strehl(m.get("strehl"), m.get("strehl_uncertainty"))
            return (f"{head} job {m.get('job')} iteration {m.get('iteration')}: Strehl {strehl}, residual "
                    f"{_num(m.get('residual_rms'))} waves" + (" (rejected)" if m.get("rejected") else ""))  # fmt: skip
        return f"{head} job {m.get('job')} {m.get('state', '')}"
    rest = {k: v for k, v in m.items() if k not in ("topic", "time")}
    return f"{head} {rest}"


def for_json(m: dict) -> dict:
    """The message as JSON can carry it: a frame's pixels as their shape and type, not the values."""
    return {
        k: ({"shape": list(v.shape), "dtype": str(v.dtype)} if isinstance(v, np.ndarray) else v) for k, v in m.items()
    }


def history_table(result: dict, reference: bool) -> str:
    """The calibration runs (or reference changes) as a table with local times."""
    rows = result.get("history" if reference else "runs") or []
    if not rows:
        return "(none)"
    if reference:
        # "back" is what reference.restore takes: 0 is the current one
        lines = [f"{'back':>4s}  {'time':19s}  {'source':11s}  {'rms waves':>9s}  {'by':18s}  note"]
        for back, r in enumerate(rows):
            c = np.asarray(r.get("coefficients") or [0.0], float)
            rms = float(wavefront_rms(c))
            by = r.get("client") or "-"
            lines.append(f"{back:4d}  {local_time(r.get('time')):19s}  {r.get('source', ''):11s}  {rms:9.4f}  "
                         f"{by:18s}  {r.get('note', '')}")  # fmt: skip
        return "\n".join(lines)
    # the Strehl a run left on the loop: its final measurement (records from before it: the best iteration's)
    lines = [f"{'time':19s}  {'job':12s}  {'Strehl start -> left on the loop':>34s}  {'best':>4s}  run"]
    for r in rows:
        strehl = r.get("strehl") or []
        final = r.get("final_strehl")
        left = (
            format_strehl(final, r.get("final_strehl_uncertainty"))
            if final is not None
            else (f"{_num(max(strehl))} (best iteration)" if strehl else "-")
        )
        change = f"{_num(r.get('initial_strehl'))} -> {left}"
        lines.append(f"{local_time(r.get('time')):19s}  {r.get('job', ''):12s}  {change:>34s}  "
                     f"{_num(r.get('best_iteration')):>4s}  {r.get('run_dir', '')}")  # fmt: skip
    return "\n".join(lines)
