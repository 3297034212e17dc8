"""The layers of docs/architecture.md hold: import contracts, and what a light import loads."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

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


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_the_reconstruction_loads_no_application_driver_or_simulator():
    loaded = loaded_by("calibration.reconstruct")
    assert "calibration.reconstruct" in loaded
    above = [m for m in loaded if m.startswith(("aoctl.daemon", "aoctl.control", "aoctl.config", "drivers", "sim"))]
    assert above == []


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_the_control_layer_loads_no_simulator():
    loaded = loaded_by("aoctl.control.calibrate")
    assert "aoctl.control.loop" in loaded
    assert [m for m in loaded if m.split(".")[0] == "sim" or m.startswith(("aoctl.daemon", "aoctl.cli"))] == []


def test_import_contracts_are_kept():
    tool = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or shutil.which("lint-imports")
    assert tool is not None, "import-linter is a dev dependency: pip install -e '.[dev]'"
    out = subprocess.run([tool, "--no-cache"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-3000:]


def _module_imports(package: Path, prefix: str) -> dict[str, set[str]]:
    """Each module of `package` -> the modules of the same package it imports (at the top or in a function)."""
    import ast

    graph: dict[str, set[str]] = {}
    for path in package.rglob("*.py"):
        name = ".".join((prefix, *path.relative_to(package).with_suffix("").parts)).removesuffix(".__init__")
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: level 1 is the module's own package
                    parts = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
                    parts = parts[: len(parts) - (node.level - 1)]
                    base = ".".join([*parts, base]) if base else ".".join(parts)
                if node.module is None:  # from . import a, b: the submodules a and b
                    found.update(f"{base}.{alias.name}" for alias in node.names)
                else:
                    found.add(base)
            elif isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names)
        graph[name] = {m for m in found if m.startswith(prefix + ".") and m != name}
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path, node, nxt]
            if nxt in graph and not state.get(nxt):
                found = visit(nxt, [*path, node])
                if found:
                    return found
        state[node] = 2
        return None

    for start in sorted(graph):
        if not state.get(start):
            found = visit(start, [])
            if found:
                return found
    return None


def test_no_module_of_the_commands_or_the_control_imports_one_that_imports_it_back():
    for package, prefix in ((ROOT / "aoctl" / "cli", "aoctl.cli"), (ROOT / "aoctl" / "control", "aoctl.control")):
        assert _cycle(_module_imports(package, prefix)) is None, _cycle(_module_imports(package, prefix))
