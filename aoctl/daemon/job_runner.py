"""Long operations as jobs, one at a time, each on its own thread holding the devices.

A job pauses the loop for its length and resumes it after (unless something stopped it on
the way); an error ends the job as `failed` with a code, never the daemon.  A safe state
asked for during a job cancels it and ramps when it has ended.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from aoctl.core.errors import InputError
from aoctl.process import adopt_in_thread
from drivers.errors import DeviceError, OutOfRange

from . import messages as msg
from .jobs import Cancelled, Job, JobTable
from .loop_runner import LoopRunner
from .messages import ProtocolError
from .telemetry import Telemetry

log = logging.getLogger("aoctl.daemon")


class JobRunner:
    def __init__(self, jobs: JobTable, runner: LoopRunner, telemetry: Telemetry) -> None:
        self.jobs, self.runner, self.telemetry = jobs, runner, telemetry
        self._safe_after = False  # mirror.safe came during the job

    def running(self) -> Job | None:
        return self.jobs.running()

    def refuse_while_running(self) -> None:
        """`busy` while a job holds the devices, or the mirror is frozen for a shot."""
        job = self.jobs.running()
        if job is not None:
            raise ProtocolError(msg.BUSY, f"job {job.id} ({job.kind}) holds the devices; wait or cancel it")
        self.refuse_while_frozen()

    def refuse_while_frozen(self) -> None:
        shot = self.runner.shot
        if shot is not None:
            left = max(0.0, shot["until"] - time.time())
            raise ProtocolError(
                msg.BUSY, f"the mirror is frozen for shot {shot['id']} for {left:.1f} s more (shot.release ends it)"
            )

    def start(self, kind: str, work: Callable[[Job], dict]) -> dict:
        self.refuse_while_frozen()
        running = self.jobs.running()
        if running is not None:
            raise ProtocolError(msg.BUSY, f"job {running.id} ({running.kind}) is running")
        job = Job(kind)
        self.jobs.add(job)
        threading.Thread(target=self._run, args=(job, work), name=f"aoctl-job-{kind}", daemon=True).start()
        self.telemetry.publish("job", {"job": job.id, "kind": kind, "state": "running"})
        return job.info().model_dump()

    def safe_when_done(self, job: Job) -> None:
        """Cancel `job`; the mirror ramps to safe as soon as it has ended."""
        self._safe_after = True
        job.cancel_requested.set()

    def cancel_running(self) -> None:
        job = self.jobs.running()
        if job is not None:
            job.cancel_requested.set()

    def _run(self, job: Job, work: Callable[[Job], dict]) -> None:
        adopt_in_thread()
        with self.runner.hardware:
            self.runner.suspend()
            self._finish(job, work)
            if self._safe_after:
                self._safe_after = False
                self.runner.switch_off()
                try:
                    self.runner.go_safe()
                except DeviceError as e:
                    self.runner.on_fault(e)
            self.runner.resume()
        info = job.info()
        self.telemetry.publish("job", {"job": job.id, "kind": job.kind, "state": info.state, "error": info.error})
        level = "info" if info.state == "done" else "warning"
        self.telemetry.event("job", f"{job.kind} job {job.id} {info.state}", level, job=job.id)

    def _finish(self, job: Job, work: Callable[[Job], dict]) -> None:
        """Run the work; its outcome as the job's state, result or error."""
        try:
            job.finish("done", result=work(job))
        except Cancelled as e:  # a cancel asked of the job (a calibration restores its reference first)
            job.finish("cancelled", error={"code": "cancelled", "message": str(e)})
        except (DeviceError, OutOfRange) as e:
            self.runner.on_fault(e)
            job.finish("failed", error={"code": msg.DEVICE_ERROR, "message": f"{type(e).__name__}: {e}"})
        except InputError as e:
            job.finish("failed", error={"code": msg.BAD_REQUEST, "message": str(e)})
        except Exception as e:  # noqa: BLE001 - the job fails, the daemon lives
            log.exception("job %s (%s) failed", job.id, job.kind)
            job.finish("failed", error={"code": msg.INTERNAL, "message": f"{type(e).__name__}: {e}"})

    def status(self, job_id: str | None) -> dict:
        if job_id is None:
            return {"jobs": [j.info().model_dump() for j in self.jobs.all()]}
        return self._get(job_id).info().model_dump()

    def cancel(self, job_id: str) -> dict:
        job = self._get(job_id)
        job.cancel_requested.set()
        return job.info().model_dump()

    def _get(self, job_id: str) -> Job:
        job = self.jobs.get(job_id)
        if job is None:
            raise ProtocolError(msg.NOT_FOUND, f"no job {job_id!r}")
        return job
