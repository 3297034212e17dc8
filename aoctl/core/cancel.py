"""A cancel request that long computations see without being handed it: `abort_when(check)` around a call,
`raise_if_cancelled()` inside its loops (each L-BFGS evaluation, each Misell round).

The check is a context variable, so it belongs to the thread (and task) that set it: a job's
cancel stops that job's reconstruction and nobody else's.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar

from .errors import Cancelled

_check: ContextVar[tuple[Callable[[], bool], str] | None] = ContextVar("aoctl_cancel_check", default=None)


@contextmanager
def abort_when(should_abort: Callable[[], bool], message: str = "cancelled") -> Iterator[None]:
    """Within the block, `raise_if_cancelled()` raises Cancelled(message) once `should_abort()` is true."""
    token = _check.set((should_abort, message))
    try:
        yield
    finally:
        _check.reset(token)


def raise_if_cancelled() -> None:
    """Cancelled if the innermost `abort_when` of this thread has been asked to stop; cheap otherwise."""
    current = _check.get()
    if current is not None and current[0]():
        raise Cancelled(current[1])
