"""The calibration report: read back from a run directory's files, plotted with axes and scales, one HTML page."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from aoctl.cli.main import main
from aoctl.control.report import plots, read_run, write_report
from aoctl.core.errors import InputError
from tests.run_rig import run_dir


def test_the_record_names_every_panel_and_its_strehl(tmp_path):
    record = read_run(run_dir(tmp_path))
    assert [(p.label, p.strehl) for p in record.panels] == [
        ("start", 0.5), ("iteration 1", 0.95), ("iteration 2, rejected", 0.90), ("iteration 2, best again", 0.95),
        ("iteration 3", 0.99), ("final: iteration 3's reference", 0.985),
    ]  # fmt: skip
    for p in record.panels:  # background (bias) off, unit flux, the spot on the optical axis
        assert p.image.sum() == pytest.approx(1.0)
        assert np.unravel_index(np.argmax(p.image), p.image.shape) in [(64, 64), (63, 64), (64, 63), (63, 63)]
        assert abs(np.median(p.image[:8])) < 1e-5
    estimate, true = record.result.left_on_loop()
    assert (estimate.value, true) == (0.985, 0.984)
    assert record.missing == []


def test_the_strehl_plot_zooms_on_the_iterations_and_marks_best_and_rejected(tmp_path):
    fig = plots.strehl_figure(read_run(run_dir(tmp_path)))
    full, zoom, residual = fig.axes
    assert full.get_ylim() == (0, 1.05)
    low, high = zoom.get_ylim()
    assert 0.85 < low < 0.90 and 0.992 < high < 1.01  # the rejected 0.90 and the fitting limit 0.992 inside
    labels = {line.get_label() for line in zoom.get_lines()}
    assert {"best: its reference left on the loop", "rejected update (undone)", "mirror fitting limit"} <= labels
    assert [t.get_text() for t in zoom.get_xticklabels()][-1] == "final"
    assert residual.get_yscale() == "log" and "waves" in residual.get_ylabel()


def test_focal_panels_share_one_scale_and_maps_are_centred_on_zero(tmp_path):
    record = read_run(run_dir(tmp_path))
    fig = plots.focal_figure(record)
    images = [im for a in fig.axes for im in a.get_images()]
    assert len(images) == 1 + len(record.panels)
    assert {im.get_clim() for im in images} == {(0, float(record.diffraction_limited.max()))}
    assert all("λF/D" in a.get_xlabel() for a in fig.axes if a.get_images())
    assert any("fraction of the frame" in a.get_ylabel() for a in fig.axes)  # the colourbar
    for fig in (plots.reference_figure(record), plots.estimates_figure(record)):
        for im in (im for a in fig.axes for im in a.get_images()):
            low, high = im.get_clim()
            assert low == -high and high > 0
        titles = " ".join(a.get_title() for a in fig.axes)
        assert "RMS" in titles and "PV" in titles


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_aoctl_report_makes_one_self_contained_page(tmp_path, capsys):
    run = run_dir(tmp_path)
    assert main(["report", str(run)]) == 0
    paths = capsys.readouterr().out.split()
    assert {Path(p).name for p in paths} == {
        "strehl_residual.png", "focal_images.png", "reference.png", "estimates.png", "report.html"
    }  # fmt: skip
    html = (run / "report.html").read_text()
    assert len(re.findall(r'src="data:image/png;base64,[A-Za-z0-9+/=]{100,}"', html)) == 4
    assert "http" not in html.replace("arxiv", "")  # nothing fetched from elsewhere
    assert "vertical coma" in html and "primary spherical" in html  # the coefficient table, named
    assert "0.985 +- 0.004 estimated, 0.984 true" in html  # the final measurement, not the best estimate
    assert "update rejected (it gave 0.9000)" in html
    assert "(+1.50, -1.25)" in html and "(-0.50, +3.75)" in html  # each plane's position, iteration 3
    unseen = re.search(r"volts on the modes the sensors do not see</h2>.*?</table>", html, re.S).group(0)
    rows = [re.findall(r"<td>([^<]*)</td>", row) for row in re.findall(r"<tr>(<td>.*?)</tr>", unseen)]
    assert rows[0] == ["0", "80.0", "150.0", "180", "-"] and rows[1][-1] == "held at rest" and rows[3][-1] == "0.012"


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_a_run_without_the_final_measurement_or_a_frames_file_still_reports(tmp_path):
    run = run_dir(tmp_path, rejected=False, with_final=False)
    (run / "frames" / "iteration_02.npz").unlink()
    record = read_run(run)
    assert record.missing == ["iteration_02.npz"]
    estimate, true = record.result.left_on_loop()
    assert (estimate.value, true) == (0.99, 0.987)  # what the best iteration measured
    write_report(run)
    assert "iteration_02.npz" in (run / "report.html").read_text()


@pytest.mark.parametrize(
    "spoil, says",
    [
        (lambda run: (run / "result.json").unlink(), "wrote no result.json and no ended.json: it was killed"),
        (lambda run: [(run / n).unlink() for n in ("result.json", "config.json")], "result.json: not found"),
        (lambda run: [(run / "result.json").unlink(), (run / "ended.json").write_text("{}")], "ended.json: state"),
        (lambda run: (run / "result.json").write_text("{"), "not readable as JSON"),
        (lambda run: (run / "result.json").write_text(json.dumps({"initial_strehl": "x"})), "result.json"),
        (lambda run: (run / "frames" / "iteration_01.npz").write_bytes(b"junk"), "not a frames file"),
    ],
)
def test_aoctl_report_refuses_what_a_run_does_not_write_in_one_line(tmp_path, capsys, spoil, says):
    run = run_dir(tmp_path)
    spoil(run)
    with pytest.raises(InputError, match=says):
        read_run(run)
    assert main(["report", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert says in err[-1] and "Traceback" not in "".join(err)
