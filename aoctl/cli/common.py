"""What the command-line verbs share: config sections overridden by flags, status lines."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable

from pydantic import BaseModel, ValidationError

from aoctl.core.errors import InputError, describe_validation_error


def with_flags(section: BaseModel, args: argparse.Namespace, keys: Iterable[str]):
    """`section` with the flags among `keys` that were given; a bad value is a one-line InputError naming the flag."""
    overrides = {k: getattr(args, k) for k in keys if getattr(args, k, None) is not None}
    try:
        return type(section).model_validate({**section.model_dump(), **overrides})
    except ValidationError as e:
        raise InputError(describe_validation_error(e, flag=True)) from None


def add_config_flag(p: argparse.ArgumentParser) -> None:
    """`--config` after the verb too; SUPPRESS keeps the one given before the verb when this one is not."""
    p.add_argument("--config", default=argparse.SUPPRESS, help="configuration file (as before the verb)")


def say(text: str) -> None:
    """A status line on stderr (stdout stays for --json)."""
    print(text, file=sys.stderr, flush=True)
