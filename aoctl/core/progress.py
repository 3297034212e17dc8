"""Progress of long steps on stderr: a tqdm bar on a terminal, plain lines elsewhere (journal, files, pipes).

The code doing a step reports `(label, done, total)`; whoever runs it decides whether and how that is
shown: the command line makes a `StepProgress`, the daemon turns it into job progress, library use
shows nothing.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

from tqdm import tqdm

StepCallback = Callable[[str, int, int], None]  # (what, done, total)


def silent(label: str, done: int, total: int) -> None:
    """A StepCallback that shows nothing."""


class StepProgress:
    """One bar (or line) per label: opened at its first report, closed when done reaches total or the label
    changes.  Without a terminal, a line at the start, every `every_s` seconds, and at the end with its time."""

    def __init__(self, stream: TextIO | None = None, every_s: float = 2.0, tty: bool | None = None) -> None:
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.every_s = every_s
        self._label: str | None = None
        self._bar: tqdm | None = None
        self._t0 = 0.0
        self._last: float | None = None  # when the last line was printed; None: none yet for this label

    def __call__(self, label: str, done: int, total: int) -> None:
        if label != self._label:
            self.close()
            self._label, self._t0, self._last = label, time.perf_counter(), None
            if self.tty:
                self._bar = tqdm(total=total, desc=label, file=self.stream, leave=False, dynamic_ncols=True)
        now = time.perf_counter()
        if self._bar is not None:
            self._bar.total = total
            self._bar.update(done - self._bar.n)
        elif done >= total or self._last is None or now - self._last >= self.every_s:
            self._last = now
            tail = f" ({now - self._t0:.1f} s)" if done >= total else ""
            print(f"{label}: {done}/{total}{tail}", file=self.stream, flush=True)
        if done >= total:
            self.close()

    def under(self, label: str) -> StepCallback:
        """A StepCallback that shows every step reported to it under `label`: the caller's name for a
        procedure's steps (with counts the caller knows, such as how many electrodes)."""
        return lambda _step, done, total: self(label, done, total)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        self._bar, self._label = None, None

    def __enter__(self) -> StepProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
