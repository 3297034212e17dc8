"""config.toml as a plain document: which file ($AOCTL_CONFIG), its TOML, and the placeholders
of the lab template that must be filled in.  Light (no numpy, no devices), so that a thin
client can read its [daemon] section alone."""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

from .errors import InputError

ENV_VAR = "AOCTL_CONFIG"
PLACEHOLDER = "<fill in"


def read_toml(path: str | os.PathLike, what: str = "file") -> dict:
    """The parsed TOML document at `path`; InputError naming the file on any problem."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(f"{p}: no such {what}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{p}: unreadable ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{p}: not valid TOML ({e})") from None


def placeholders(raw: object, where: str = "") -> list[str]:
    """Dotted keys whose value is still a placeholder ("<fill in: ...>") of systemd/config.lab.toml."""
    if isinstance(raw, dict):
        return [k for key, value in raw.items() for k in placeholders(value, f"{where}.{key}" if where else key)]
    if isinstance(raw, list):
        return [k for i, value in enumerate(raw) for k in placeholders(value, f"{where}[{i}]")]
    if isinstance(raw, str) and raw.strip().lower().startswith(PLACEHOLDER):
        return [where]
    return []


def config_document(path: str | os.PathLike | None = None) -> tuple[Path | None, dict]:
    """(file, its TOML) for `path`, else $AOCTL_CONFIG, else (None, {}) for the built-in defaults.
    InputError while a placeholder is left."""
    path = path if path is not None else os.environ.get(ENV_VAR)
    if path is None:
        return None, {}
    p = Path(path)
    raw = read_toml(p, "configuration file")
    left = placeholders(raw)
    if left:
        raise InputError(f"{p}: fill in the placeholders first: {', '.join(left)}")
    return p, raw
