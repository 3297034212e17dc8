"""The AO service: devices, loop, calibration and state, driven by commands from any thread.

Threads: the loop thread steps the closed loop while it runs; a job thread runs one long
operation at a time (interaction matrix, phase diversity, calibration); the command
thread calls the methods here.  Whoever touches the hardware holds `_hw`; while a job
holds it, commands that need the devices answer "busy" at once, and `status` never
waits for anything.  A driver error stops the loop; the safety layer has already ramped
the mirror to its safe state, the channels are re-synchronised, an event goes out.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from aoctl import __version__
from aoctl.config import Config
from aoctl.control.calibrate import Calibration, CalibrationAborted, new_run_dir
from aoctl.devices import Devices
from aoctl.errors import InputError
from aoctl.files import atomic_write
from aoctl.session import build_loop, build_reconstructor, calibration_config, run_calibration
from drivers.errors import DeviceError, DeviceTimeout, OutOfRange

from . import messages as msg
from .jobs import Cancelled, Job, JobTable
from .messages import ProtocolError
from .state import CalibrationRecord, StateStore
from .telemetry import Telemetry
from .topics import TOPIC_MODELS

log = logging.getLogger("aoctl.service")

CAMERA_TIMEOUTS_TO_STOP = 5  # consecutive WFS frame timeouts that stop the loop


def next_slot(slot: float, now: float, period: float) -> float:
    """The publish time after `slot`, served at `now`: a fixed rate (the next slot follows this one,
    not the time it was served); after a stall of more than a period, one period from now."""
    return slot + period if now - slot < period else now + period


class AOService:
    def __init__(self, config: Config, devices: Devices, state: StateStore, telemetry: Telemetry) -> None:
        self.config, self.devices, self.state, self.telemetry = config, devices, state, telemetry
        self.loop = build_loop(devices, config)
        self.jobs = JobTable()
        self.fault: str | None = None
        self.started = time.time()
        self.heartbeat = time.monotonic()  # the loop thread's; the watchdog checks it
        self._hw = threading.RLock()
        self._loop_on = threading.Event()
        self._stop = threading.Event()
        self._reconstructors: dict[tuple, Callable] = {}
        self._saturated = False
        self._resume_after_job = False  # the loop ran when the job started: it runs again after
        self._safe_after_job = False  # mirror.safe came during the job
        self._frames = (0, 4)  # WFS frames on telemetry: every N loop steps (0: off), binning
        self._measured = None  # the latest WFS measurement a wfs.* command took itself
        self._restore()
        self._thread = threading.Thread(target=self._run_loop, name="aoctl-loop", daemon=True)
        self._thread.start()

    # --- start and stop ----------------------------------------------------------------
    def _restore(self) -> None:
        ref = self.state.state.reference.coefficients
        if len(ref) > self.loop.modal.n_modes:
            raise InputError(
                f"{self.state.state_file}: the saved reference has {len(ref)} modes, the loop holds "
                f"{self.loop.modal.n_modes} (loop.reference_modes)"
            )
        self.loop.set_reference(np.asarray(ref, float))
        m = self.state.matrices
        if m is None:
            return
        expected = (2 * self.loop.wfs.sub.count, self.devices.mirror.n_electrodes)
        if m.interaction.shape != expected:
            self.telemetry.event(
                "state",
                f"saved interaction matrix {m.interaction.shape} does not fit this WFS and mirror {expected}; "
                "measure it again",
                "warning",
            )
            return
        self.loop.interaction = m.interaction
        self.loop.update_control()
        log.info("restored the interaction matrix of %s", time.ctime(m.time))

    def close(self) -> None:
        """Stop the loop and any job (cancelled), wait for them; the devices are closed by their owner."""
        self._loop_on.clear()
        job = self.jobs.running()
        if job is not None:
            job.cancel_requested.set()
        self._stop.set()
        self._thread.join(timeout=5.0)
        with self._hw:  # a cancelled job has given the devices back
            pass

    def alive(self, stale_s: float = 5.0) -> bool:
        """The loop thread is running and not stuck."""
        return self._thread.is_alive() and time.monotonic() - self.heartbeat < stale_s

    # --- the loop thread ---------------------------------------------------------------
    def _run_loop(self) -> None:
        period = 1.0 / self.config.daemon.telemetry_rate_hz
        next_publish = 0.0
        timeouts = 0
        while not self._stop.is_set():
            self.heartbeat = time.monotonic()
            if not self._loop_on.is_set() or self.jobs.running() is not None:
                self._loop_on.wait(0.05) if not self._loop_on.is_set() else time.sleep(0.05)
                continue
            if not self._hw.acquire(timeout=0.1):
                continue
            try:
                if not self._loop_on.is_set():
                    continue
                saturations = self.loop.stats.saturations
                self.loop.step()
                timeouts = 0
                self._note_saturation(self.loop.stats.saturations > saturations)
            except DeviceTimeout as e:
                timeouts += 1
                self.telemetry.event("fault", f"WFS frame timed out ({timeouts} in a row): {e}", "warning")
                if timeouts >= CAMERA_TIMEOUTS_TO_STOP:
                    self._on_fault(e)
            except DeviceError as e:
                self._on_fault(e)
            except Exception as e:  # noqa: BLE001 - the loop stops, the daemon lives
                log.exception("loop step failed")
                self._on_fault(e)
            finally:
                self._hw.release()
            every, binning = self._frames
            last = self.loop.last_frame
            if every and last is not None and self.loop.stats.steps % every == 0:
                self.telemetry.publish_frame(
                    {"camera": "wfs", "frame_number": last.frame_number, "binning": binning,
                     "exposure_s": last.exposure_s},
                    bin_frame(last.pixels, binning),
                )  # fmt: skip
            now = time.monotonic()
            if now >= next_publish:
                next_publish = next_slot(next_publish, now, period)
                self.telemetry.publish("loop", self._loop_stats())

    def _note_saturation(self, saturated: bool) -> None:
        """An event when the loop starts hitting the safety limits and when it stops (not every step)."""
        if saturated != self._saturated:
            self._saturated = saturated
            if saturated:
                self.telemetry.event("limits", "loop commands projected into the safety limits", "warning")
            else:
                self.telemetry.event("limits", "loop commands within the safety limits again")

    def _on_fault(self, error: Exception) -> None:
        """Stop the loop; the channels follow what the safety layer left on the mirror."""
        self._loop_on.clear()
        self.fault = f"{type(error).__name__}: {error}"
        try:
            self.devices.channels.resync()
        except DeviceError as e:
            log.error("could not read the mirror after the fault: %s", e)
        self.telemetry.event("fault", f"loop stopped: {self.fault}", "error")
        self.telemetry.event("loop", "stopped", "warning", running=False)
        mirror = self.devices.mirror
        if mirror.last_applied is None:
            self.telemetry.event("mirror", f"state unknown: {mirror.unknown}; the mirror will not move", "error")

    def _loop_stats(self) -> dict[str, Any]:
        s = self.loop.stats
        return {
            "running": self._loop_on.is_set(),
            "steps": s.steps,
            "residual_rms_px": s.residual_rms_px,
            "residual_rms_waves": s.residual_rms_waves,
            "rate_hz": s.rate_hz,
            "latency_ms": s.latency_s * 1e3,
            "saturations": s.saturations,
            "valid_subapertures": s.valid_subapertures,
            "gain": self.loop.config.gain,
            "leak": self.loop.config.leak,
        }

    # --- helpers -----------------------------------------------------------------------
    def _devices(self, fn: Callable[[], Any], wait_s: float = 2.0) -> Any:
        """Run fn holding the hardware; busy while a job holds it; driver errors as error replies."""
        self._refuse_during_job()
        if not self._hw.acquire(timeout=wait_s):
            raise ProtocolError(msg.BUSY, "the devices are busy")
        try:
            return fn()
        except OutOfRange as e:
            raise ProtocolError(msg.OUT_OF_RANGE, str(e)) from None
        except DeviceError as e:
            self._on_fault(e)
            raise ProtocolError(msg.DEVICE_ERROR, str(e)) from None
        finally:
            self._hw.release()

    def _stop_loop(self) -> bool:
        """Stop the loop (and keep a running job from restarting it); True if it was running.

        Without a job, waits until the loop thread is out of its step; with one, the loop is not
        stepping anyway and waiting would block the command thread for the job's length.
        """
        was = self._loop_on.is_set() or self._resume_after_job
        self._loop_on.clear()
        self._resume_after_job = False
        if self.jobs.running() is None and self._hw.acquire(timeout=2.0):
            self._hw.release()
        if was:
            self.telemetry.event("loop", "stopped", running=False)
        return was

    def _measurement(self):
        """The latest WFS measurement: the running loop's, or during a job its last one (read-only
        commands are never busy), or else a fresh frame."""
        latest = self.loop.last if self.loop.last is not None else self._measured
        if (self._loop_on.is_set() or self.jobs.running() is not None) and latest is not None:
            return latest
        self._measured = self._devices(self.loop.measure)
        return self._measured

    # --- commands ----------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        job = self.jobs.running()
        mirror = self.devices.mirror
        applied = mirror.last_applied
        ref = self.loop.reference
        return {
            "daemon": {
                "version": __version__,
                "schema": msg.SCHEMA_VERSION,
                "pid": os.getpid(),
                "uptime_s": time.time() - self.started,
            },
            "loop": {
                **self._loop_stats(),
                "interaction_matrix": self.loop.control is not None,
                "modes_kept": None if self.loop.control is None else self.loop.control.modes_kept,
            },
            "mirror": {
                "electrodes": mirror.n_electrodes,
                "writes": mirror.writes,
                "state": "known" if applied is not None else "unknown",
                "unknown": mirror.unknown if applied is None else None,
                "max_abs_v": None if applied is None else float(np.max(np.abs(applied))),
                "safe_v": mirror.limits.safe_v,
                "controller": mirror.driver.safety_report(),
            },
            "simulated": list(self.devices.simulated),
            "reference": {
                "rms_waves": float(np.sqrt(np.sum(ref[3:] ** 2))),
                "source": self.state.state.reference.source,
                "time": self.state.state.reference.time,
            },
            "strehl": self._strehl(),
            "job": None if job is None else {"job": job.id, "kind": job.kind, "progress": job.progress},
            "fault": self.fault,
            "telemetry": {"sent": self.telemetry.sent, "dropped": self.telemetry.dropped},
        }

    def publish_heartbeat(self) -> None:
        job = self.jobs.running()
        self.telemetry.publish(
            "heartbeat",
            {
                "uptime_s": time.time() - self.started,
                "loop_running": self._loop_on.is_set(),
                "loop_thread_alive": self.alive(),
                "mirror_state": "known" if self.devices.mirror.last_applied is not None else "unknown",
                "job": None if job is None else job.id,
                "fault": self.fault,
            },
        )

    def describe(self) -> dict:
        """What this daemon understands: a client checks it before sending a field or command it needs."""
        return {
            "version": __version__,
            "schema": msg.SCHEMA_VERSION,
            "commands": {name: (model.__doc__ or "").strip() for name, model in msg.COMMANDS.items()},
            "controlling": sorted(msg.CONTROLLING),
            "telemetry": {"topics": sorted(TOPIC_MODELS), "frame_topics": ["frame"]},
            "error_codes": list(msg.ERROR_CODES),
        }

    def _strehl(self) -> dict | None:
        """The latest calibration's Strehl estimate (its best iteration), with its age."""
        runs = self.state.state.calibrations
        if not runs or not runs[0].strehl:
            return None
        run = runs[0]
        return {"estimate": max(run.strehl), "time": run.time, "age_s": time.time() - run.time, "job": run.job}

    def loop_start(self) -> dict:
        job = self.jobs.running()
        if job is not None:
            raise ProtocolError(msg.BUSY, f"job {job.id} ({job.kind}) holds the devices")
        if self.loop.control is None:
            raise ProtocolError(msg.NOT_READY, "no interaction matrix: run interaction.measure first")
        if self._loop_on.is_set():
            return {"running": True}
        self.fault = None
        self.loop._t_last = None
        self._loop_on.set()
        self.telemetry.event("loop", "started", running=True)
        return {"running": True}

    def loop_stop(self) -> dict:
        self._refuse_during_job()  # a job runs the loop its own way; mirror.safe is never refused
        self._stop_loop()
        return {"running": False}

    def loop_gain(self, gain: float, leak: float | None) -> dict:
        self._refuse_during_job()
        try:
            self.loop.set_gain(gain, leak)
        except ValueError as e:
            raise ProtocolError(msg.OUT_OF_RANGE, str(e).splitlines()[0]) from None
        return {"gain": self.loop.config.gain, "leak": self.loop.config.leak}

    def mirror_flat(self) -> dict:
        self._refuse_during_job()
        self._stop_loop()
        n = self.devices.mirror.n_electrodes
        self._devices(lambda: self.devices.channels.update({"loop": np.zeros(n), "calibration": np.zeros(n)}))
        return self.mirror_get()

    def mirror_safe(self, by: str = "") -> dict:
        """Ramp to safe now; during a job, cancel it and ramp as soon as it has ended.  Never refused,
        whoever holds control; who asked is logged."""
        job = self.jobs.running()
        who = f" by {by}" if by else ""
        if job is not None:
            self._safe_after_job = True
            self._stop_loop()
            job.cancel_requested.set()
            self.telemetry.event(
                "mirror", f"safe state requested{who}: job {job.id} cancelled, ramping when it ends", by=by
            )
            return {"pending": True, "job": job.id}
        self.telemetry.event("mirror", f"safe state requested{who}", by=by)
        self._stop_loop()
        self._devices(self._go_safe)
        return {"pending": False} | self.mirror_get()

    def _go_safe(self) -> None:
        self.devices.mirror.go_safe()
        self.devices.channels.resync()
        self.telemetry.event("mirror", "ramped to the safe state")

    def _refuse_during_job(self) -> None:
        job = self.jobs.running()
        if job is not None:
            raise ProtocolError(msg.BUSY, f"job {job.id} ({job.kind}) holds the devices; wait or cancel it")

    def mirror_get(self) -> dict:
        ch = self.devices.channels
        applied = self.devices.mirror.last_applied
        return {
            "applied_v": None if applied is None else applied.tolist(),
            "state": "known" if applied is not None else "unknown",
            "channels": {name: ch.get(name).tolist() for name in ch.names},
        }

    def wfs_slopes(self) -> dict:
        """Slopes (px) along rows and columns per subaperture, their validity, and the reference's."""
        m = self._measurement()
        r = self.loop.reference_slopes()
        n = len(r) // 2
        return {
            "slopes_row_px": m.slopes_px[:, 0].tolist(),
            "slopes_col_px": m.slopes_px[:, 1].tolist(),
            "valid": m.valid.tolist(),
            "reference_row_px": r[:n].tolist(),
            "reference_col_px": r[n:].tolist(),
        }

    def wfs_wavefront(self) -> dict:
        m = self._measurement()
        slopes, valid = m.stacked()
        coefficients = self.loop.modal.fit(slopes, valid)
        coefficients[:1] = 0.0
        error = coefficients - self.loop.reference
        return {
            "coefficients": coefficients.tolist(),
            "error_coefficients": error.tolist(),
            "error_rms_waves": float(np.sqrt(np.sum(error[3:] ** 2))),
            "valid_subapertures": int(m.valid.sum()),
        }

    def telemetry_frames(self, every: int, binning: int) -> dict:
        self._frames = (every, binning)
        return {"wfs_every": every, "binning": binning}

    def reference_get(self) -> dict:
        """The saved reference record, its coefficients always the loop's full length (Noll j = 1..)."""
        record = self.state.state.reference.model_dump()
        record["coefficients"] = self.loop.reference.tolist()
        return record

    def reference_set(self, coefficients: list[float], source: str = "set", note: str = "") -> dict:
        n = self.loop.modal.n_modes
        if len(coefficients) > n:
            raise ProtocolError(msg.OUT_OF_RANGE, f"the reference holds {n} Noll modes, got {len(coefficients)}")
        job = self.jobs.running()
        if job is not None and source != "calibration":
            raise ProtocolError(msg.BUSY, f"job {job.id} ({job.kind}) is using the reference")
        c = np.zeros(n)
        c[: len(coefficients)] = coefficients
        record = self.state.set_reference(c, source, note)  # saved before the loop follows it
        self.loop.set_reference(c)
        self.telemetry.event("reference", f"reference {source}", coefficients=record.coefficients)
        return record.model_dump()

    def reference_history(self, limit: int) -> dict:
        s = self.state.state
        items = [s.reference, *s.reference_history][:limit]
        return {"history": [r.model_dump() for r in items]}

    def calibration_history(self, limit: int) -> dict:
        return {"runs": [r.model_dump() for r in self.state.state.calibrations[:limit]]}

    # --- jobs --------------------------------------------------------------------------
    def start_job(self, kind: str, work: Callable[[Job], dict]) -> dict:
        running = self.jobs.running()
        if running is not None:
            raise ProtocolError(msg.BUSY, f"job {running.id} ({running.kind}) is running")
        job = Job(kind)
        self.jobs.add(job)
        threading.Thread(target=self._run_job, args=(job, work), name=f"aoctl-job-{kind}", daemon=True).start()
        self.telemetry.publish("job", {"job": job.id, "kind": kind, "state": "running"})
        return job.info().model_dump()

    def _run_job(self, job: Job, work: Callable[[Job], dict]) -> None:
        with self._hw:
            self._resume_after_job = self._loop_on.is_set()
            self._loop_on.clear()
            try:
                result = work(job)
                job.finish("done", result=result)
            except (Cancelled, CalibrationAborted) as e:
                job.finish("cancelled", error={"code": "cancelled", "message": str(e)})
            except (DeviceError, OutOfRange) as e:
                self._on_fault(e)
                self._resume_after_job = False
                job.finish("failed", error={"code": msg.DEVICE_ERROR, "message": f"{type(e).__name__}: {e}"})
            except InputError as e:
                job.finish("failed", error={"code": msg.BAD_REQUEST, "message": str(e)})
            except Exception as e:  # noqa: BLE001 - the job fails, the daemon lives
                log.exception("job %s (%s) failed", job.id, job.kind)
                job.finish("failed", error={"code": msg.INTERNAL, "message": f"{type(e).__name__}: {e}"})
            if self._safe_after_job:
                self._safe_after_job = self._resume_after_job = False
                try:
                    self._go_safe()
                except DeviceError as e:
                    self._on_fault(e)
            if self._resume_after_job and self.loop.control is not None and not self._stop.is_set():
                self._loop_on.set()
            self._resume_after_job = False
        info = job.info()
        self.telemetry.publish("job", {"job": job.id, "kind": job.kind, "state": info.state, "error": info.error})
        level = "info" if info.state == "done" else "warning"
        self.telemetry.event("job", f"{job.kind} job {job.id} {info.state}", level, job=job.id)

    def job_status(self, job_id: str | None) -> dict:
        if job_id is None:
            return {"jobs": [j.info().model_dump() for j in self.jobs.all()]}
        job = self.jobs.get(job_id)
        if job is None:
            raise ProtocolError(msg.NOT_FOUND, f"no job {job_id!r}")
        return job.info().model_dump()

    def job_cancel(self, job_id: str) -> dict:
        job = self.jobs.get(job_id)
        if job is None:
            raise ProtocolError(msg.NOT_FOUND, f"no job {job_id!r}")
        job.cancel_requested.set()
        return job.info().model_dump()

    def interaction_measure(self) -> dict:
        def work(job: Job) -> dict:
            def progress(done: int, total: int) -> None:
                job.check_cancel()
                job.report(done / total, f"electrode {done}/{total}")

            self.loop.measure_interaction_matrix(progress=progress)
            c = self.loop.control
            self.state.set_matrices(self.loop.interaction, c.matrix, c.modes_kept)
            return {"modes_kept": c.modes_kept, "singular_values": c.singular_values.tolist()}

        return self.start_job("interaction.measure", work)

    def _calibration(self, config: Config) -> Calibration:
        """A calibration object for acquisitions only (no reconstruction)."""
        return Calibration(
            self.loop,
            self.devices.focal_camera,
            lambda data: None,
            config.calibration,
            new_run_dir(config.calibration.run_root),
            truth=self.devices.truth,
        )

    def diversity_acquire(self, diversity: list[float] | None, frames_per_plane: int | None) -> dict:
        self._need_interaction()
        update = {k: v for k, v in {"diversity": diversity, "frames_per_plane": frames_per_plane}.items() if v}
        settings = self.config.calibration.model_copy(update=update)
        config = calibration_config(self.config.model_copy(update={"calibration": settings}))

        def work(job: Job) -> dict:
            cal = self._calibration(config)
            cal.should_abort = job.cancel_requested.is_set
            acq = cal.acquire(self.loop.reference.copy())
            path = cal.run_dir / "planes.npz"
            averaged = acq.averaged
            atomic_write(
                path,
                lambda f: np.savez_compressed(
                    f, images=averaged, frames=acq.frames, diversity=np.asarray(settings.diversity)
                ),
            )
            return {
                "path": str(path),
                "diversity": list(settings.diversity),
                "background_adu": acq.backgrounds.tolist(),
                "exposures_s": acq.exposures_s.tolist(),
                "strehl": cal.strehl(acq),
                "true_strehl": acq.true_strehl,
            }

        return self.start_job("diversity.acquire", work)

    def calibrate(self, iterations: int | None, modes: int | None, gain: float | None) -> dict:
        self._need_interaction()
        update = {k: v for k, v in {"iterations": iterations, "modes": modes, "gain": gain}.items() if v is not None}
        try:
            settings = type(self.config.calibration).model_validate({**self.config.calibration.model_dump(), **update})
            config = calibration_config(self.config.model_copy(update={"calibration": settings}))
        except (ValueError, InputError) as e:
            raise ProtocolError(msg.BAD_REQUEST, str(e).splitlines()[0]) from None

        def work(job: Job) -> dict:
            reconstruct = self._reconstructor(config)
            before = self.loop.reference.copy()

            def progress(item) -> None:
                event = item.model_dump(exclude_none=True)
                job.report(item.iteration / settings.iterations, f"iteration {item.iteration}", event)
                self.telemetry.publish("calibration", {"job": job.id, "state": "iteration", **event})

            self.telemetry.publish("calibration", {"job": job.id, "state": "started", **update})
            try:
                result, plots = run_calibration(
                    self.devices, self.loop, config, reconstruct, progress, job.cancel_requested.is_set
                )
            except BaseException:
                self.loop.set_reference(before)
                self.telemetry.publish("calibration", {"job": job.id, "state": "ended without a result"})
                raise
            self.reference_set(result.reference, "calibration", note=f"job {job.id}, {result.run_dir}")
            self.state.add_calibration(
                CalibrationRecord(
                    time=time.time(),
                    job=job.id,
                    run_dir=result.run_dir,
                    initial_strehl=result.initial_strehl,
                    strehl=[r.strehl for r in result.iterations],
                    best_iteration=result.best_iteration,
                    reference=result.reference,
                    coefficients=[r.coefficients for r in result.iterations],
                )
            )
            doc = result.model_dump(exclude_none=True) | {"plots": [str(p) for p in plots]}
            self.telemetry.publish("calibration", {"job": job.id, "state": "done", "result": doc})
            return doc

        return self.start_job("calibrate", work)

    def _need_interaction(self) -> None:
        self._refuse_during_job()  # busy before not_ready: the running job may be the first matrix
        if self.loop.control is None:
            raise ProtocolError(msg.NOT_READY, "no interaction matrix: run interaction.measure first")

    def _reconstructor(self, config: Config) -> Callable:
        c = config.calibration
        key = (c.modes, c.method, c.pixel_scale, tuple(c.diversity))
        if key not in self._reconstructors:
            self._reconstructors[key] = build_reconstructor(config, self.devices.focal_camera.sensor_shape)
        return self._reconstructors[key]


def bin_frame(pixels: np.ndarray, binning: int) -> np.ndarray:
    """Sum `binning` x `binning` blocks (rows and columns beyond a whole block are dropped), uint32."""
    h, w = (pixels.shape[0] // binning) * binning, (pixels.shape[1] // binning) * binning
    p = pixels[:h, :w].astype(np.uint32)
    return p.reshape(h // binning, binning, w // binning, binning).sum(axis=(1, 3), dtype=np.uint32)
