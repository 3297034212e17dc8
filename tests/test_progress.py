"""Progress of long steps: plain lines without a terminal, a bar on one, closed when a step is done."""

import io

from aoctl.core.progress import StepProgress


def test_without_a_terminal_each_step_prints_its_start_and_its_end_with_the_time():
    out = io.StringIO()
    with StepProgress(out, every_s=3600) as steps:
        for done in range(5):
            steps("interaction matrix", done, 4) if done <= 4 else None
        planes = steps.under("iteration 1: diversity planes")  # the caller's label for a procedure's own steps
        for done in range(4):
            planes("acquiring", done, 3)
    lines = out.getvalue().splitlines()
    assert lines[0] == "interaction matrix: 0/4"
    assert lines[1].startswith("interaction matrix: 4/4 (") and lines[1].endswith(" s)")
    assert lines[2] == "iteration 1: diversity planes: 0/3"
    assert lines[3].startswith("iteration 1: diversity planes: 3/3 (")
    assert len(lines) == 4  # nothing in between within every_s


def test_on_a_terminal_a_bar_is_drawn_and_closed():
    out = io.StringIO()
    steps = StepProgress(out, tty=True)
    steps("reconstructing", 0, 10)
    steps("reconstructing", 7, 10)
    assert steps._bar is not None and steps._bar.n == 7
    assert "reconstructing" in out.getvalue() and "/10" in out.getvalue()
    steps("reconstructing", 10, 10)
    assert steps._bar is None  # done: closed, the next label gets its own
