"""The calibration report of a run directory: PNG plots and one self-contained HTML page.

Everything is made from the files the run wrote (result.json, config.json, frames/), so the report
written at the end of a run and the one `aoctl report RUN_DIR` writes later are the same.
"""

from .page import write_report
from .record import FocusPanel, RunRecord, read_run

__all__ = ["FocusPanel", "RunRecord", "read_run", "write_report"]
