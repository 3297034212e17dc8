"""A Strehl ratio estimated from focal frames, with its uncertainty, and how every client writes it.

Light on purpose (math and pydantic only): the command line's client verbs print it without
loading numpy or torch.
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field


class StrehlEstimate(BaseModel):
    """A Strehl ratio estimated from focal frames and its standard uncertainty (aoctl/control/strehl.py; None:
    one frame per plane, whose noise cannot be told)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    value: float = Field(description="the estimate (a ratio; noise can put it above 1)")
    uncertainty: float | None = Field(None, ge=0, description="one standard deviation, same units")

    def __str__(self) -> str:
        return format_strehl(self.value, self.uncertainty)


def format_strehl(value: float | None, uncertainty: float | None) -> str:
    """'0.987 +- 0.004' (three decimals, or as many as the uncertainty needs); 'n/a' where there is no value."""
    if value is None:
        return "n/a"
    if uncertainty is None:
        return f"{value:.3f} (uncertainty unknown)"
    digits = 3 if uncertainty >= 0.001 or uncertainty == 0 else min(6, -math.floor(math.log10(uncertainty)))
    return f"{value:.{digits}f} +- {uncertainty:.{digits}f}"
