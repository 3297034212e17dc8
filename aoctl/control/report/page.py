"""write_report: the run's figures as PNG files and report.html, one page with the figures inlined."""

from __future__ import annotations

import base64
import io
from pathlib import Path

import numpy as np
from jinja2 import Environment, PackageLoader, select_autoescape

from aoctl.core.estimate import format_strehl
from aoctl.core.files import atomic_write
from aoctl.core.optics.metrics import wavefront_rms
from aoctl.core.optics.zernike import noll_name

from . import plots
from .record import RunRecord, read_run

DPI = 110

_env = Environment(loader=PackageLoader("aoctl.control.report", "templates"), autoescape=select_autoescape())
_env.filters["strehl"] = format_strehl  # value|strehl(uncertainty): '0.987 +- 0.004'


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


def _coefficient_rows(record: RunRecord) -> list[dict]:
    r = record.result
    ref = np.asarray(r.reference)
    last = np.asarray(r.iterations[-1].coefficients) if r.iterations else np.zeros(0)
    return [
        {
            "j": j,
            "name": noll_name(j),
            "reference": float(ref[j - 1]),
            "estimate": float(last[j - 1]) if j <= len(last) else None,
            "corrected": j <= record.settings.modes,
        }
        for j in range(2, len(ref) + 1)
    ]


def render_html(record: RunRecord, figures: dict[str, bytes]) -> str:
    """The report page: summary, figures (inlined PNG), the iteration and coefficient tables; for a run
    that did not finish, how it ended first, then what it had done."""
    r = record.result
    if r is None:
        return _env.get_template("report.html.j2").render(
            run=record.run_dir.name, r=None, s=record.settings, ending=record.ending, figures={}
        )
    final, final_true = r.left_on_loop()
    return _env.get_template("report.html.j2").render(
        run=record.run_dir.name,
        r=r,
        s=record.settings,
        ending=record.ending,
        final=final,
        final_true=final_true,
        reference_rms=float(wavefront_rms(np.asarray(r.reference))),
        seconds=sum(i.seconds for i in r.iterations),
        rejected=sum(i.rejected for i in r.iterations),
        registration=None if r.registration is None else r.registration.summary(),
        diversity=None if r.diversity_check is None else r.diversity_check.summary(),
        pointing_cost=next((i.pointing_cost_strehl for i in reversed(r.iterations) if not i.rejected), None),
        missing=record.missing,
        figures={name: base64.b64encode(png).decode() for name, png in figures.items()},
        coefficients=_coefficient_rows(record),
    )


def write_report(run_dir: str | Path) -> list[Path]:
    """strehl_residual.png, focal_images.png, reference.png, estimates.png and report.html in `run_dir`."""
    record = read_run(run_dir)
    made = {}
    if record.result is not None:
        made = {
            "strehl_residual": plots.strehl_figure(record),
            "focal_images": plots.focal_figure(record),
            "reference": plots.reference_figure(record),
            "estimates": plots.estimates_figure(record),
        }
    figures = {name: _png(fig) for name, fig in made.items() if fig is not None}
    out = []
    for name, png in figures.items():
        out.append(atomic_write(record.run_dir / f"{name}.png", lambda f, png=png: f.write(png)))
    html = render_html(record, figures).encode()
    out.append(atomic_write(record.run_dir / "report.html", lambda f: f.write(html)))
    return out
