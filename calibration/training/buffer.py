"""The circular training buffer of Rodimkov et al. sec. 3.2.2, refreshed by generator processes.

The buffer lives in shared memory.  Chunk k (a fixed number of samples, made from its own
seed) always lands in slot k mod (capacity / chunk), and chunks are inserted strictly in
order, only up to the limit the trainer has allowed.  So the buffer's content before any
optimiser step is a function of the step alone: a resumed run sees the very batches an
uninterrupted one would, however fast the generators run.  Insertion and extraction take
the same lock, so no batch ever holds a half-written sample.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np
import torch
import torch.multiprocessing as tmp

from aoctl.core.errors import AoctlError
from aoctl.core.optics.allocator import keep_freed_memory
from aoctl.core.progress import StepCallback, silent

FILLING = "filling the training buffer"  # the step wait_for reports


class GeneratorDiedError(AoctlError):
    """A generator process exited while the trainer waited for its data."""


class ChunkMaker(Protocol):
    """Makes chunk k: images (chunk, C, H, W) and coefficients (chunk, modes); picklable."""

    def __call__(self, k: int) -> tuple[np.ndarray, np.ndarray]: ...


class CircularBuffer:
    """Fixed-size shared buffer of (images, coefficients), filled chunk by chunk."""

    def __init__(self, capacity: int, chunk: int, image_shape: tuple[int, ...], n_coefficients: int, ctx=None) -> None:
        if capacity % chunk:
            raise ValueError(f"capacity {capacity} must be a multiple of chunk {chunk}")
        ctx = ctx or tmp.get_context("spawn")
        self.capacity, self.chunk = capacity, chunk
        self.slots = capacity // chunk
        self.images = torch.zeros((capacity, *image_shape), dtype=torch.float16).share_memory_()
        self.coefficients = torch.zeros((capacity, n_coefficients), dtype=torch.float32).share_memory_()
        self.slot_chunk = torch.full((self.slots,), -1, dtype=torch.int64).share_memory_()
        self._next = ctx.Value("q", 0, lock=False)  # next chunk to insert
        self._allowed = ctx.Value("q", 0, lock=False)  # chunks < allowed may be inserted
        self._stopped = ctx.Value("b", 0, lock=False)
        self._held = ctx.Value("q", -1, lock=False)  # the chunk whose turn it is, held back for want of permission
        self._cond = ctx.Condition()

    @property
    def inserted(self) -> int:
        """Chunks inserted so far (chunk ids 0 .. inserted - 1)."""
        with self._cond:
            return self._next.value

    def start_at(self, first_chunk: int) -> None:
        """Begin (or resume) with chunk `first_chunk` as the next to insert."""
        with self._cond:
            self._next.value = self._allowed.value = first_chunk
            self._cond.notify_all()

    def allow(self, chunks: int) -> None:
        """Let the generators insert every chunk with id < `chunks`."""
        with self._cond:
            self._allowed.value = max(self._allowed.value, chunks)
            self._cond.notify_all()

    def stop(self) -> None:
        with self._cond:
            self._stopped.value = 1
            self._cond.notify_all()

    @property
    def held_back(self) -> int:
        """The chunk whose turn it is but that waits for `allow` (-1: none has waited yet)."""
        with self._cond:
            return self._held.value

    @property
    def stopped(self) -> bool:
        return bool(self._stopped.value)

    def insert(self, k: int, images: np.ndarray, coefficients: np.ndarray, poll_s: float = 0.5) -> bool:
        """Write chunk k once it is its turn and allowed; False if the buffer was stopped first."""
        if len(images) != self.chunk or len(coefficients) != self.chunk:
            raise ValueError(f"chunk {k} holds {len(images)} samples, the buffer takes {self.chunk}")
        parent = os.getppid()
        with self._cond:
            while not (self._stopped.value or (self._next.value == k and k < self._allowed.value)):
                if self._next.value == k:
                    self._held.value = k
                self._cond.wait(poll_s)
                if os.getppid() != parent:  # the trainer died: nobody will ever allow this chunk
                    return False
            if self._stopped.value:
                return False
            lo = (k % self.slots) * self.chunk
            self.images[lo : lo + self.chunk] = torch.as_tensor(images, dtype=torch.float16)
            self.coefficients[lo : lo + self.chunk] = torch.as_tensor(coefficients, dtype=torch.float32)
            self.slot_chunk[k % self.slots] = k
            self._next.value = k + 1
            self._cond.notify_all()
        return True

    def wait_for(
        self,
        chunks: int,
        check: Callable[[], None],
        poll_s: float = 0.5,
        step_progress: StepCallback = silent,
    ) -> None:
        """Block until `chunks` chunks are in; `check` runs between polls and raises on a dead generator;
        `step_progress(FILLING, chunks in, chunks)` is told at each poll and at the end."""
        while True:
            with self._cond:
                done = self._cond.wait_for(lambda: self._next.value >= chunks, poll_s)
                have = self._next.value
            step_progress(FILLING, min(have, chunks), chunks)
            if done:
                return
            check()

    def sample(self, indices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Copies of the samples at `indices`: images as float32, coefficients."""
        with self._cond:
            return self.images[indices].float(), self.coefficients[indices].clone()


def _produce(buffer: CircularBuffer, make: ChunkMaker, first: int, stride: int, threads: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the trainer stops us
    torch.set_num_threads(threads)  # a generator process: its own entry point
    keep_freed_memory()
    k = first
    while not buffer.stopped:
        images, coefficients = make(k)
        if not buffer.insert(k, images, coefficients):
            return
        k += stride


class Generators:
    """Generator processes that keep the buffer refreshed; chunk k is made by process k mod n."""

    def __init__(self, buffer: CircularBuffer, make: ChunkMaker, n: int, threads: int = 1, ctx=None) -> None:
        self.buffer, self.make, self.n, self.threads = buffer, make, n, threads
        self.ctx = ctx or tmp.get_context("spawn")
        self.processes: list = []

    def start(self, first_chunk: int) -> None:
        self.buffer.start_at(first_chunk)
        self.processes = [
            self.ctx.Process(
                target=_produce,
                args=(self.buffer, self.make, first_chunk + i, self.n, self.threads),
                name=f"aoctl-generator-{i}",
                daemon=True,
            )
            for i in range(self.n)
        ]
        for p in self.processes:
            p.start()

    def check(self) -> None:
        """Raise GeneratorDiedError if any generator has exited while the buffer still runs."""
        if self.buffer.stopped:
            return
        for i, p in enumerate(self.processes):
            if p.exitcode is not None:
                raise GeneratorDiedError(
                    f"generator process {i} (pid {p.pid}) died with exit code {p.exitcode}; "
                    "its traceback, if any, is on stderr above"
                )

    def stop(self, timeout_s: float = 10.0) -> None:
        self.buffer.stop()
        deadline = time.monotonic() + timeout_s
        for p in self.processes:
            if p.pid is None:  # never started
                continue
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.terminate()
                p.join(1.0)

    def __enter__(self) -> Generators:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
