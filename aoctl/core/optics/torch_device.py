"""Checked selection of the torch device ("cpu", "cuda", "cuda:N") that computations run on."""

from __future__ import annotations

import torch

from aoctl.core.errors import InputError


def resolve_device(name: str | torch.device) -> torch.device:
    """The torch.device for `name`, or an InputError saying why it cannot be used here."""
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError, TypeError):
        raise InputError(f"device {name!r} is not a torch device (use cpu, cuda or cuda:N)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"device {name!r}: this machine has no usable CUDA device (torch {torch.__version__})")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise InputError(f"device {name!r}: only {torch.cuda.device_count()} CUDA device(s) here")
    elif dev.type != "cpu":
        raise InputError(f"device {name!r}: only cpu and cuda are supported")
    return dev
