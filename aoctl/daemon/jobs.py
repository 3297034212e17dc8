"""Long operations as jobs: an id, a state, progress, a result or an error, and cancel."""

from __future__ import annotations

import threading
import time
import uuid
from collections import OrderedDict
from typing import Any, Literal

from pydantic import BaseModel, Field

from aoctl.core.errors import Cancelled

JobState = Literal["running", "done", "failed", "cancelled"]


class JobInfo(BaseModel):
    """What `job.status` reports about one job."""

    job: str
    kind: str
    state: JobState
    progress: float = Field(description="0..1")
    message: str = ""
    started: float = Field(description="Unix time")
    finished: float | None = None
    result: dict[str, Any] | None = None
    error: dict[str, str] | None = None
    events: list[dict[str, Any]] = Field(default_factory=list, description="progress items, e.g. iterations")


class Job:
    def __init__(self, kind: str) -> None:
        self.id = uuid.uuid4().hex[:12]
        self.kind = kind
        self.state: JobState = "running"
        self.progress = 0.0
        self.message = ""
        self.started = time.time()
        self.finished: float | None = None
        self.result: dict[str, Any] | None = None
        self.error: dict[str, str] | None = None
        self.events: list[dict[str, Any]] = []
        self.cancel_requested = threading.Event()
        self._lock = threading.Lock()

    def check_cancel(self) -> None:
        if self.cancel_requested.is_set():
            raise Cancelled(f"job {self.id} cancelled")

    def report(self, progress: float, message: str = "", event: dict | None = None) -> None:
        with self._lock:
            self.progress = max(0.0, min(1.0, progress))
            self.message = message
            if event is not None:
                self.events.append(event)

    def finish(self, state: JobState, result: dict | None = None, error: dict | None = None) -> None:
        with self._lock:
            self.state, self.result, self.error = state, result, error
            self.finished = time.time()
            if state == "done":
                self.progress = 1.0

    def info(self) -> JobInfo:
        with self._lock:
            return JobInfo(
                job=self.id,
                kind=self.kind,
                state=self.state,
                progress=self.progress,
                message=self.message,
                started=self.started,
                finished=self.finished,
                result=self.result,
                error=self.error,
                events=list(self.events),
            )


class JobTable:
    """The recent jobs, newest last; at most one running."""

    def __init__(self, keep: int = 50) -> None:
        self._jobs: OrderedDict[str, Job] = OrderedDict()
        self._keep = keep
        self._lock = threading.Lock()

    def add(self, job: Job) -> None:
        with self._lock:
            self._jobs[job.id] = job
            while len(self._jobs) > self._keep:
                self._jobs.popitem(last=False)

    def get(self, job_id: str) -> Job | None:
        with self._lock:
            return self._jobs.get(job_id)

    def all(self) -> list[Job]:
        with self._lock:
            return list(self._jobs.values())

    def running(self) -> Job | None:
        with self._lock:
            return next((j for j in self._jobs.values() if j.state == "running"), None)
