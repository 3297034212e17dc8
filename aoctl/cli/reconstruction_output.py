"""What `aoctl reconstruct` prints: the samples' summary, how well each fit explains its frames, the
coefficients by Noll index and name; `--map` writes the wavefront maps."""

from __future__ import annotations

from pathlib import Path

from aoctl.core.errors import InputError

MAX_COLUMNS = 6  # samples shown side by side in the coefficient table (--json for every one)
MAX_MAPS = 12  # samples drawn by --map


def summary_table(report) -> str:
    lines = [
        f"method {report.method}"
        + (f" ({' -> '.join(report.stages)})" if len(report.stages) > 1 else "")
        + f", objective {report.objective}, {report.modes} Noll modes, "
        f"{len(report.results)} sample(s); waves RMS",
        f"{'sample':>6} {'rms (waves)':>11} {'residual':>10} {'efficiency':>10} {'objective':>10} {'s':>7}",
    ]
    for i, r in enumerate(report.results):
        res = f"{r.residual_rms:10.2e}" if r.residual_rms is not None else f"{'-':>10}"
        eff = f"{r.efficiency:10.4f}" if r.efficiency is not None else f"{'-':>10}"
        obj = f"{r.objective:10.5f}" if r.objective is not None else f"{'-':>10}"
        lines.append(f"{i:>6} {r.rms:11.4f} {res} {eff} {obj} {r.seconds:7.2f}")
    return "\n".join(lines)


def match_lines(report) -> list[str]:
    """Per sample, how the fit explains each plane's frame (the frame objective's figures), where known."""
    out = []
    for i, r in enumerate(report.results[:MAX_COLUMNS]):
        if not r.planes:
            continue
        chi2 = ", ".join(f"{p.chi2_per_pixel:.2f}" for p in r.planes)
        unexplained = ", ".join(f"{100 * p.unexplained:.1f} %" for p in r.planes)
        out.append(f"match, sample {i}: chi2 per pixel {chi2}; light unexplained {unexplained} (per plane)")
    return out


def coefficient_table(report) -> str:
    from aoctl.core.optics.zernike import noll_name

    shown = report.results[:MAX_COLUMNS]
    head = f"{'j':>3} {'aberration':<30}" + "".join(f" {'sample ' + str(i):>9}" for i in range(len(shown)))
    lines = [head]
    for j in range(2, report.modes + 1):
        values = "".join(f" {r.coefficients[j - 1]:+9.4f}" for r in shown)
        lines.append(f"{j:>3} {noll_name(j):<30}{values}")
    if len(report.results) > len(shown):
        lines.append(f"(samples {len(shown)}-{len(report.results) - 1}: --json for every sample's vector)")
    return "\n".join(lines)


def check_map_path(path: str) -> Path:
    """--map's PNG path, checked before any work is done."""
    out = Path(path)
    if out.suffix.lower() != ".png":
        raise InputError(f"--map writes a PNG: give a path ending in .png, not {out.name!r}")
    if not out.parent.is_dir():
        raise InputError(f"--map: the folder {out.parent} does not exist")
    return out


def write_maps(report, out: Path) -> Path:
    """The first MAX_MAPS samples' wavefront maps in one PNG at `out` (checked: check_map_path), one colour
    scale centred on 0."""
    from aoctl.control.report.plots import maps_figure

    shown = report.results[:MAX_MAPS]
    fig = maps_figure(
        [r.coefficients for r in shown],
        [f"sample {i}" for i in range(len(shown))],
        f"reconstructed wavefront ({report.method}, Noll 2-{report.modes})",
    )
    fig.savefig(out, dpi=110)
    return out
