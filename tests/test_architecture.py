"""The layers of docs/architecture.md hold: import contracts, and what a light import loads."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def loaded_by(module: str) -> list[str]:
    """The project's modules a fresh interpreter has loaded after `import module`."""
    code = (
        f"import json, sys; import {module}; "
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('aoctl', 'drivers', 'calibration', 'sim'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def test_the_reconstruction_loads_no_application_driver_or_simulator():
    loaded = loaded_by("calibration.reconstruct")
    assert "calibration.reconstruct" in loaded
    above = [m for m in loaded if m.startswith(("aoctl.daemon", "aoctl.control", "aoctl.config", "drivers", "sim"))]
    assert above == []


def test_the_control_layer_loads_no_simulator():
    loaded = loaded_by("aoctl.control.calibrate")
    assert "aoctl.control.loop" in loaded
    assert [m for m in loaded if m.split(".")[0] == "sim" or m.startswith(("aoctl.daemon", "aoctl.cli"))] == []


def test_import_contracts_are_kept():
    tool = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or shutil.which("lint-imports")
    assert tool is not None, "import-linter is a dev dependency: pip install -e '.[dev]'"
    out = subprocess.run([tool, "--no-cache"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-3000:]
