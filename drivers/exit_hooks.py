"""The mirror's safe state at interpreter exit and on SIGTERM/SIGINT, whoever owns the process.

`install()` (called by every SafeMirror that opens) registers an atexit hook that closes (ramps
to safe) every open SafeMirror.  Signal handlers are the process's business: its entry point
calls `install_signal_handlers()` (aoctl's do, through aoctl.process.applied), after which
SIGTERM and SIGINT unwind normally and the same hook runs.  A script of its own that opens a
mirror should call it too.  Inside `shielded()` (a ramp to safe) those signals wait until the
block has ended.
"""

from __future__ import annotations

import atexit
import logging
import signal
import threading
import weakref
from collections.abc import Iterator
from contextlib import contextmanager

log = logging.getLogger("aoctl.mirror")

_live: weakref.WeakSet = weakref.WeakSet()  # the open SafeMirrors
_hooks_lock = threading.Lock()
_hooks_installed = False
_shield = threading.local()  # per thread: inside a ramp to safe, signals wait until it ends


def _make_all_safe() -> None:
    for mirror in list(_live):
        try:
            mirror.close()
        except Exception as e:  # noqa: BLE001 - at exit, report and go on with the others
            log.error("could not bring %s to its safe state at exit: %s", mirror.name, e)


def _on_signal(signum, frame) -> None:
    """SIGTERM/SIGINT: unwind normally (context managers close their mirrors, atexit covers the rest);
    during a ramp to safe the signal is held until the ramp has ended."""
    if getattr(_shield, "depth", 0):
        _shield.pending = signum
        log.warning("signal %d during a ramp to safe: handled when the ramp ends", signum)
        return
    _raise_for(signum)


def _raise_for(signum: int) -> None:
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise SystemExit(128 + signum)


@contextmanager
def shielded() -> Iterator[None]:
    """Hold SIGTERM/SIGINT (with our handlers) until the block ends, then act on them."""
    _shield.depth = getattr(_shield, "depth", 0) + 1
    try:
        yield
    finally:
        _shield.depth -= 1
        pending = getattr(_shield, "pending", None)
        if not _shield.depth and pending is not None:
            _shield.pending = None
            _raise_for(pending)


def install() -> None:
    """The atexit hook that brings every open mirror to its safe state; once per process."""
    global _hooks_installed
    with _hooks_lock:
        if not _hooks_installed:
            atexit.register(_make_all_safe)
            _hooks_installed = True


def install_signal_handlers() -> dict:
    """SIGTERM/SIGINT unwind normally (mirrors go safe), where the process left them at their defaults.
    Main thread only.  Returns the handlers replaced, for the caller to put back."""
    install()
    previous = {}
    if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None):
        previous[signal.SIGTERM] = signal.signal(signal.SIGTERM, _on_signal)
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        previous[signal.SIGINT] = signal.signal(signal.SIGINT, _on_signal)
    return previous


def register(mirror) -> None:
    _live.add(mirror)


def unregister(mirror) -> None:
    _live.discard(mirror)
