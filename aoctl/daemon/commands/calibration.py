"""interaction.measure, diversity.acquire, calibrate, calibration.history: jobs on the devices."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from aoctl.config import Config
from aoctl.control.acquisition import DiversityAcquisition
from aoctl.control.run_record import RunRecorder, new_run_dir
from aoctl.core.errors import InputError
from aoctl.core.files import atomic_write
from aoctl.session import build_reconstructor, calibration_config, focal_model_shape, run_calibration

from .. import messages as msg
from ..jobs import Job
from ..messages import ProtocolError
from ..state import CalibrationRecord
from . import SystemParts, need_interaction
from .reference import ReferenceCommands

MEASURE_FIRST_SHARE = 0.2  # of a calibration's progress, when it measures the interaction matrix first


class CalibrationCommands:
    def __init__(self, parts: SystemParts, reference: ReferenceCommands) -> None:
        self.p = parts
        self.reference = reference
        self._reconstructors: dict[tuple, Callable] = {}  # built once per setting: the network loads once

    def interaction_measure(self) -> dict:
        return self.p.jobs.start("interaction.measure", lambda job: self._measure_interaction(job))

    def _measure_interaction(self, job: Job, share: float = 1.0, prefix: str = "") -> dict:
        """Push-pull pokes into the interaction and control matrices, saved; the job's progress runs to `share`."""
        p = self.p
        what = "each electrode, then each mirror mode" if p.loop.config.modal_pokes else "each electrode"

        def progress(_step: str, done: int, total: int) -> None:
            job.check_cancel()
            job.report(share * done / total, f"{prefix}push-pull {done}/{total} ({what})")

        p.loop.measure_interaction_matrix(step_progress=progress)
        c = p.loop.control
        mount = None if p.loop.tiptilt is None else p.loop.tiptilt.interaction
        p.state.set_matrices(p.loop.interaction, c.matrix, c.modes_kept, p.loop.interaction_noise, mount)
        note = p.loop.noise_note()
        if note:
            p.telemetry.event("loop", note, "warning")
        return {
            "modes_kept": c.modes_kept,
            "singular_values": c.singular_values.tolist(),
            "noise_floor": c.noise_floor,
            "dropped_for_noise": c.dropped_for_noise,
        }

    def diversity_acquire(self, diversity: list[float] | None, frames_per_plane: int | None) -> dict:
        p = self.p
        need_interaction(p)
        update = {k: v for k, v in {"diversity": diversity, "frames_per_plane": frames_per_plane}.items() if v}
        settings = p.config.calibration.model_copy(update=update)
        config = calibration_config(p.config.model_copy(update={"calibration": settings}))

        def work(job: Job) -> dict:
            run_dir = new_run_dir(config.calibration.run_root)
            planes = DiversityAcquisition(  # acquisitions only: no reconstruction
                p.loop,
                p.devices.focal_camera,
                config.calibration,
                RunRecorder(run_dir, config.calibration.run_root),
                truth=p.devices.truth,
                should_abort=job.cancel_requested.is_set,
            )
            acq = planes.acquire(p.loop.reference.copy())
            path = run_dir / "planes.npz"
            averaged = acq.averaged
            atomic_write(
                path,
                lambda f: np.savez_compressed(
                    f,
                    images=averaged,
                    frames=acq.frames,
                    **({} if acq.camera_frames is None else {"camera_frames": acq.camera_frames}),
                    diversity=np.asarray(settings.diversity),
                ),
            )
            strehl = planes.strehl(acq)
            return {
                "path": str(path),
                "diversity": list(settings.diversity),
                "background_adu": acq.backgrounds.tolist(),
                "exposures_s": acq.exposures_s.tolist(),
                "strehl": strehl.value,
                "strehl_uncertainty": strehl.uncertainty,
                "true_strehl": acq.true_strehl,
            }

        return p.jobs.start("diversity.acquire", work)

    def calibrate(
        self, iterations: int | None, modes: int | None, gain: float | None, client: str | None = None
    ) -> dict:
        """A calibration job; on a daemon with no interaction matrix the job measures one first (its
        first fifth of the progress, and says so), for every client alike."""
        p = self.p
        p.jobs.refuse_while_running()
        measure_first = p.loop.control is None
        update = {k: v for k, v in {"iterations": iterations, "modes": modes, "gain": gain}.items() if v is not None}
        try:
            settings = type(p.config.calibration).model_validate({**p.config.calibration.model_dump(), **update})
            config = calibration_config(p.config.model_copy(update={"calibration": settings}))
        except (ValueError, InputError) as e:
            raise ProtocolError(msg.BAD_REQUEST, str(e).splitlines()[0]) from None

        start = MEASURE_FIRST_SHARE if measure_first else 0.0

        def work(job: Job) -> dict:
            if measure_first:
                p.telemetry.event("job", f"calibration job {job.id}: no interaction matrix, measuring one first")
                job.report(0.0, "no interaction matrix: measuring one first")
                self._measure_interaction(job, MEASURE_FIRST_SHARE, "interaction matrix first: ")
            reconstruct = self._reconstructor(config)
            before = p.loop.reference.copy()

            def progress(item) -> None:
                event = item.model_dump(exclude_none=True)
                done = start + (1 - start) * item.iteration / settings.iterations
                job.report(done, f"iteration {item.iteration}", event)
                p.telemetry.publish("calibration", {"job": job.id, "state": "iteration", **event})

            p.telemetry.publish("calibration", {"job": job.id, "state": "started", **update})
            try:
                result, plots = run_calibration(
                    p.devices, p.loop, config, reconstruct, progress, job.cancel_requested.is_set
                )
            except BaseException:
                p.loop.set_reference(before)
                p.telemetry.publish("calibration", {"job": job.id, "state": "ended without a result"})
                raise
            self.reference.set(
                result.reference,
                "calibration",
                note=f"job {job.id}, {result.run_dir}",
                client=client,
                job=job.id,
                run_dir=result.run_dir,
                iteration=result.best_iteration,
            )
            p.state.add_calibration(
                CalibrationRecord(
                    time=time.time(),
                    job=job.id,
                    run_dir=result.run_dir,
                    initial_strehl=result.initial_strehl,
                    strehl=[r.strehl for r in result.iterations],
                    best_iteration=result.best_iteration,
                    reference=result.reference,
                    coefficients=[r.coefficients for r in result.iterations],
                    final_strehl=result.final_strehl,
                    final_strehl_uncertainty=result.final_strehl_uncertainty,
                )
            )
            doc = result.model_dump(exclude_none=True) | {"plots": [str(path) for path in plots]}
            p.telemetry.publish("calibration", {"job": job.id, "state": "done", "result": doc})
            return doc

        return p.jobs.start("calibrate", work)

    def history(self, limit: int) -> dict:
        return {"runs": [r.model_dump() for r in self.p.state.state.calibrations[:limit]]}

    def _reconstructor(self, config: Config) -> Callable:
        c = config.calibration
        key = (c.modes, c.method, c.pixel_scale, tuple(c.diversity))
        if key not in self._reconstructors:
            self._reconstructors[key] = build_reconstructor(config, focal_model_shape(self.p.devices, config))
        return self._reconstructors[key]
