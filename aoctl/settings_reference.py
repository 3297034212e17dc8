"""The reference of every config.toml setting, generated from the models: docs/settings.md.

    python -m aoctl.settings_reference config.toml docs/settings.md    # after changing a setting

The shipped config.toml shows what a lab sets; every other setting keeps its default and is
listed here with it, so nothing is written twice by hand.  A setting shown in config.toml is
marked; the simulator's ([sim]) come last: a lab never reads them.
"""

from __future__ import annotations

import json
import sys
import tomllib
from pathlib import Path

from pydantic import BaseModel

from .config import Config


def _shown(table: dict, prefix: str = "") -> set[str]:
    """The dotted keys config.toml sets (a table of leaves counts as its keys)."""
    out = set()
    for key, value in table.items():
        if isinstance(value, dict) and key not in ("options",):
            out |= _shown(value, f"{prefix}{key}.")
        else:
            out.add(f"{prefix}{key}")
    return out


def _value(v) -> str:
    if isinstance(v, BaseModel):
        v = v.model_dump(mode="json")
    elif isinstance(v, tuple):
        v = [x.model_dump(mode="json") if isinstance(x, BaseModel) else x for x in v]
    text = json.dumps(v) if not isinstance(v, str) else f'"{v}"'
    return text if len(text) <= 60 else text[:57] + "..."


def _sections(model: type[BaseModel], instance: BaseModel, name: str) -> list[tuple[str, list[tuple]]]:
    """(section name, [(key, default, description)]) in the models' order, nested sections after."""
    rows, nested = [], []
    for key, field in model.model_fields.items():
        value = getattr(instance, key)
        if isinstance(value, BaseModel) and key not in ("layout",):
            nested += _sections(type(value), value, f"{name}.{key}" if name else key)
        else:
            rows.append((key, _value(value), (field.description or "").replace("|", "\\|").replace("\n", " ")))
    return ([(name, rows)] if rows else []) + nested


def render(shipped: dict) -> str:
    shown = _shown(shipped)
    sections = _sections(Config, Config(), "")
    sections.sort(key=lambda s: s[0].startswith("sim"))  # the simulator's last
    total = sum(len(rows) for _, rows in sections)
    lab = sum(1 for name, rows in sections for key, _, _ in rows if (f"{name}.{key}" if name else key) in shown)
    sim = sum(len(rows) for name, rows in sections if name.startswith("sim"))
    out = [
        "# Settings",
        "",
        "Every setting of config.toml, its default and what it does; generated from the models",
        "(`python -m aoctl.settings_reference config.toml docs/settings.md`), so it cannot drift from",
        f"them. {total} settings: {lab} shown in the shipped config.toml (marked *shown*: what a lab",
        f"sets), {sim} of the simulated bench (`[sim]`, which a lab never reads), the rest expert tuning",
        "that keeps its default unless a lab has a reason (docs/decisions.md says which data chose each",
        "default). Units are in the names; waves for wavefronts.",
        "",
    ]
    for name, rows in sections:
        out += [f"## [{name}]" if name else "## (top level)", "", "| key | default | | what |", "|---|---|---|---|"]
        for key, default, what in rows:
            mark = "shown" if (f"{name}.{key}" if name else key) in shown else ""
            out.append(f"| `{key}` | `{default}` | {mark} | {what} |")
        out.append("")
    return "\n".join(out)


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: python -m aoctl.settings_reference config.toml OUT.md", file=sys.stderr)
        return 2
    shipped = tomllib.loads(Path(argv[0]).read_text())
    Path(argv[1]).write_text(render(shipped))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
