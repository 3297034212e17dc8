"""A one-line progress display on stderr: step, loss, samples per second, ETA."""

from __future__ import annotations

import sys
import time


def _clock(seconds: float) -> str:
    s = int(max(0.0, seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class Progress:
    """Redraws in place on a terminal; elsewhere (journal, files) prints a line every `every_s`."""

    def __init__(self, total: int, start: int = 0, enabled: bool = True, every_s: float = 30.0, stream=None) -> None:
        self.total, self.start, self.enabled = total, start, enabled
        self.stream = stream or sys.stderr
        self.tty = self.enabled and self.stream.isatty()
        self.every_s = every_s
        self.t0 = time.perf_counter()
        self._last_print: float | None = None  # None: nothing printed yet (the first update prints)
        self._done = start
        self._extra: dict[str, float] = {}

    def rate(self) -> float:
        """Steps per second since this display started."""
        dt = time.perf_counter() - self.t0
        return (self._done - self.start) / dt if dt > 0 else 0.0

    def note(self, text: str) -> None:
        if self.enabled:
            print(text, file=self.stream, flush=True)

    def values(self, **extra: float) -> None:
        self._extra.update(extra)

    def update(self, done: int, **fields: float) -> None:
        self._done = done
        if not self.enabled:
            return
        now = time.perf_counter()
        recent = self._last_print is not None and now - self._last_print < self.every_s
        if not self.tty and recent and done < self.total:
            return
        self._last_print = now
        rate = self.rate()
        eta = (self.total - done) / rate if rate > 0 else float("nan")
        parts = [f"step {done}/{self.total}"]
        parts += [f"{k.replace('_', ' ')} {v:.4g}" for k, v in {**fields, **self._extra}.items()]
        parts.append(f"ETA {_clock(eta) if eta == eta else '?'}")
        line = "  ".join(parts)
        if self.tty:
            print("\r" + line.ljust(120)[:160], end="", file=self.stream, flush=True)
        else:
            print(line, file=self.stream, flush=True)

    def close(self) -> None:
        if self.tty:
            print(file=self.stream, flush=True)
