"""reference.get, reference.set, reference.reset, reference.history, reference.restore."""

from __future__ import annotations

import time

import numpy as np

from .. import messages as msg
from ..messages import ProtocolError
from . import SystemParts


class ReferenceCommands:
    def __init__(self, parts: SystemParts) -> None:
        self.p = parts

    def get(self) -> dict:
        """The saved reference record, its coefficients always the loop's full length (Noll j = 1..)."""
        record = self.p.state.state.reference.model_dump()
        record["coefficients"] = self.p.loop.reference.tolist()
        return record

    def set(self, coefficients: list[float], source: str = "set", note: str = "", **provenance) -> dict:
        """Save the reference, then let the loop follow it; `source` "calibration" is the calibration job's.
        `provenance`: who and what made it (client, job, run_dir, iteration, restored_from)."""
        p = self.p
        n = p.loop.modal.n_modes
        if len(coefficients) > n:
            raise ProtocolError(msg.OUT_OF_RANGE, f"the reference holds {n} Noll modes, got {len(coefficients)}")
        job = p.jobs.running()
        if job is not None and source != "calibration":
            raise ProtocolError(msg.BUSY, f"job {job.id} ({job.kind}) is using the reference")
        if source != "calibration":
            p.jobs.refuse_while_frozen()
        c = np.zeros(n)
        c[: len(coefficients)] = coefficients
        beyond = p.loop.out_of_range(c)
        if beyond is not None:
            raise ProtocolError(msg.OUT_OF_RANGE, beyond)
        record = p.state.set_reference(c, source, note, **provenance)  # saved before the loop follows it
        p.loop.set_reference(c)
        p.telemetry.event("reference", f"reference {source}", coefficients=record.coefficients)
        return record.model_dump()

    def history(self, limit: int) -> dict:
        s = self.p.state.state
        items = [s.reference, *s.reference_history][:limit]
        return {"history": [r.model_dump() for r in items]}

    def restore(self, back: int, client: str | None = None) -> dict:
        """The reference `back` changes ago made current again, as a new record naming the one restored."""
        s = self.p.state.state
        if back > len(s.reference_history):
            raise ProtocolError(
                msg.NOT_FOUND, f"the history holds {len(s.reference_history)} earlier references; back={back} is beyond"
            )
        old = s.reference_history[back - 1]
        what = f"{old.source} of {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(old.time))}"
        return self.set(
            old.coefficients,
            "restore",
            f"restored the {what}" + (f" ({old.note})" if old.note else ""),
            client=client,
            job=old.job,
            run_dir=old.run_dir,
            iteration=old.iteration,
            restored_from=old.time,
        )
