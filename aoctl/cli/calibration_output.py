"""What `aoctl calibrate` prints, in-process or as the daemon's job: a line per iteration, the result."""

from __future__ import annotations

import json
from pathlib import Path

from aoctl.core.estimate import format_strehl

from .common import say

ITERATION_HEADER = f"{'iter':>4} {'Strehl (+- 1 sigma)':>19} {'true':>7} {'residual (waves)':>16} {'s':>6}"


def show_iteration(item) -> None:
    """One live progress line: iteration, estimated and true Strehl, residual (waves), seconds."""
    if item.iteration == 1:
        say(ITERATION_HEADER)
    true = f"{item.true_strehl:7.3f}" if item.true_strehl is not None else "      -"
    strehl = format_strehl(item.strehl, item.strehl_uncertainty)
    say(f"{item.iteration:>4} {strehl:>19} {true} {item.residual_rms:16.4f} {item.seconds:6.1f}")


def headline(result) -> str:
    """Start -> final Strehl: the final one measured afresh on the reference left on the loop, not the best
    of the noisy estimates that chose it; the truth and fitting limit where the drivers offer them."""
    final, final_true = result.left_on_loop()
    start = format_strehl(result.initial_strehl, result.initial_strehl_uncertainty)
    where = f"estimated on the reference left on the loop, iteration {result.best_iteration}'s"
    if not result.truth_available:
        return f"Strehl {start} -> {final} ({where}; no true Strehl: these drivers offer no truth)"
    true = "" if final_true is None else f"true {result.initial_true_strehl:.3f} -> {final_true:.3f}, "
    return f"Strehl {start} -> {final} ({where}; {true}mirror fitting limit {result.fitting_limit_strehl:.3f})"


def print_result(result, plots, as_json: bool, seconds: float) -> None:
    """The result on stdout (with --json the result document alone); what it noticed on stderr."""
    for line in result.warnings:
        say(f"warning: {line}")
    if as_json:
        print(json.dumps(result.model_dump(exclude_none=True)))
        return
    print(f"{headline(result)}; {seconds:.0f} s")
    if result.registration is not None:
        print(result.registration.summary())
    if result.diversity_check is not None:
        print(result.diversity_check.summary())
    last = next((i.unseen for i in reversed(result.iterations) if i.unseen is not None), None)
    if last is not None:
        print(f"mirror at the end: {last.summary()}")
    pointing = pointing_line(result)
    if pointing is not None:
        print(pointing)
    names = ", ".join(Path(p).name for p in plots)
    print(f"report: {result.run_dir}/report.html ({names}, result.json, iterations.jsonl, frames/)")


def pointing_line(result) -> str | None:
    """What the pointing rule cost: the fitting limit with the spot held and free (a simulator's truth), and
    the last update's plan's own figure (any bench); with a tip/tilt mount, what it did.  None when there is
    nothing to say."""
    cost = next((i.pointing_cost_strehl for i in reversed(result.iterations) if not i.rejected), None)
    mount = result.tiptilt
    parts = [] if mount is None else [mount.line()]
    if mount is not None and mount.measured:
        if result.fitting_limit_free_strehl is not None:
            parts.append(f"fitting limit {result.fitting_limit_free_strehl:.3f}, the spot held by the mount")
        return f"pointing: {'; '.join(parts)}"
    if result.fitting_limit_held_strehl is not None:
        parts.append(
            f"fitting limit {result.fitting_limit_held_strehl:.3f} with the focal spot held, "
            f"{result.fitting_limit_free_strehl:.3f} free to move"
        )
    if cost is not None:
        parts.append(f"holding it cost the last update {cost:.3f} of the Strehl (its plan)")
    return f"pointing: {'; '.join(parts)}" if parts else None
