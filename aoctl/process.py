"""config.toml [process]: what is set for the whole process, in one place, by the entry points.

Nothing else in aoctl changes process-wide state: no constructor sets torch or BLAS threads, the
allocator or signal handlers.  `aoctl calibrate`, `aoctl reconstruct`, `aoctl serve` and the
other device and compute commands call `applied(settings)` once, which undoes what it set on exit.
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from pydantic import BaseModel, ConfigDict, Field


class ProcessSettings(BaseModel):
    """config.toml [process]."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    torch_threads: int | None = Field(
        1,
        ge=1,
        le=256,
        description="torch intra-op threads; one avoids thread wake-up latency on single frames (None: torch's)",
    )
    blas_threads: int | None = Field(
        1,
        ge=1,
        le=256,
        description="numpy's BLAS threads (threadpoolctl); its idle threads spin and starve the command thread "
        "(None: the library's)",
    )
    switch_interval_s: float = Field(
        0.0005, gt=0, le=0.1, description="GIL hand-over interval, s: a status request never waits behind a loop step"
    )
    keep_freed_memory: bool = Field(
        True, description="glibc keeps freed buffers (no page faults per allocation in the L-BFGS objective)"
    )


def adopt_in_thread() -> None:
    """Give the calling thread the process's torch thread count; every thread that computes calls it first.

    OpenMP thread counts are per thread: after torch.set_num_threads(1) in the main thread, a thread
    started later still ran MKL's matrix products on every core (CPU time twice the wall time on two
    cores), and the daemon's loop thread took the core its command thread needed.
    """
    import torch

    torch.set_num_threads(torch.get_num_threads())


@contextmanager
def applied(settings: ProcessSettings, safe_mirror_on_signals: bool = True) -> Iterator[None]:
    """Apply `settings` for the duration of the block, then put back what was there.

    With `safe_mirror_on_signals` (and on the main thread), SIGTERM/SIGINT unwind normally, so every
    open mirror ramps to its safe state (drivers.exit_hooks); the handlers are restored after.
    """
    import torch
    from threadpoolctl import threadpool_limits

    from aoctl.core.optics.allocator import keep_freed_memory
    from drivers import exit_hooks

    threads, interval = torch.get_num_threads(), sys.getswitchinterval()
    blas = threadpool_limits(limits=settings.blas_threads, user_api="blas")  # None: no change
    if settings.torch_threads is not None:
        torch.set_num_threads(settings.torch_threads)
    sys.setswitchinterval(settings.switch_interval_s)
    if settings.keep_freed_memory:
        keep_freed_memory()  # once per process, not undone: freed memory stays in the heap
    previous = {}
    if safe_mirror_on_signals and threading.current_thread() is threading.main_thread():
        previous = exit_hooks.install_signal_handlers()
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        blas.restore_original_limits()  # first: with this OpenBLAS it also resets torch's thread count
        torch.set_num_threads(threads)
        sys.setswitchinterval(interval)
